"""Accuracy of the published virtual temperatures against bench references (offline).

``evaluate_table(path, core, channel_map)`` imports one table with the generic preset (the
code of ``vtms-ecu import``), replays its frames through ``core`` (the daemon's
ServiceCore, via the replay engine) and scores ValveBridgeTemp, StagnantCoolantTemp,
CoolantTempEngineOutModel and OilTempModel against the reference channels (checked first,
:mod:`.checks`) and against a ``<table>.truth.csv`` when there is one (:mod:`.scoring`).
``report`` writes accuracy.json, the text table and the plots. ``vtms-ecu accuracy`` is the
command (docs/accuracy.md).
"""

from __future__ import annotations

from .checks import Flag, check_reference, lag_s
from .evaluate import OUTPUTS, REFERENCE_MAP, TRUTH_COLUMNS, RouteResult, evaluate_table
from .scoring import Metrics, at_ticks, phases, score

__all__ = [
    "OUTPUTS",
    "REFERENCE_MAP",
    "TRUTH_COLUMNS",
    "Flag",
    "Metrics",
    "RouteResult",
    "at_ticks",
    "check_reference",
    "evaluate_table",
    "lag_s",
    "phases",
    "score",
]
