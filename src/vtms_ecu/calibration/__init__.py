"""Calibration: fit the model to measured recordings and find the effects it misses.

Public API (docs/api.md; the offline extra: scipy, pandas, matplotlib):

* :func:`calibrate_files` (what ``vtms-ecu calibrate`` runs: files in, report and calibrated
  vehicle file out) and :func:`calibrate_recordings` (the same from :class:`Recording` objects);
* :func:`read_recording` (a table or CAN log -> :class:`Recording`), :func:`split_at_gaps`;
* :data:`PARAMETERS` (what a calibration fits, with bounds) and :class:`CalParameter`;
* :class:`RecordingHeat`, one recording's own warm-up heat (the check itself is
  ``vtms_ecu.calibration.consistency.consistency``: a submodule's name is never re-used here);
* :func:`run_loop` -> :class:`LoopResult`, the effect loop itself.

The names are imported on first use.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .consistency import RecordingHeat
    from .data import Recording, read_recording, split_at_gaps
    from .loop import LoopResult, run_loop
    from .parameters import PARAMETERS, CalParameter
    from .pipeline import calibrate_files, calibrate_recordings

__all__ = [
    "PARAMETERS",
    "CalParameter",
    "LoopResult",
    "Recording",
    "RecordingHeat",
    "calibrate_files",
    "calibrate_recordings",
    "read_recording",
    "run_loop",
    "split_at_gaps",
]

_LAZY = {
    "RecordingHeat": "consistency",
    "Recording": "data",
    "read_recording": "data",
    "split_at_gaps": "data",
    "LoopResult": "loop",
    "run_loop": "loop",
    "PARAMETERS": "parameters",
    "CalParameter": "parameters",
    "calibrate_files": "pipeline",
    "calibrate_recordings": "pipeline",
}


def __getattr__(name: str) -> object:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value
