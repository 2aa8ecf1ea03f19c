"""Replay of recorded CAN logs: through the service core as fast as possible, or onto a bus.

* :func:`replay` feeds the frames of one or more logs to the same
  :class:`~vtms_ecu.service.core.ServiceCore` the daemon runs, ticking on the core's period grid
  with the clock driven by the frame timestamps; one result row per publish tick
  (:class:`ReplayResult`, a pandas table: the offline extra).
* :func:`play` sends the frames of a log onto a bus on an absolute schedule (canplayer's job),
  at a chosen speed (:class:`PlayOptions`); it needs only the core install.

The names are imported on first use, so that ``play`` never imports pandas.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .engine import (
        RESULT_INPUTS,
        RESULT_OUTPUTS,
        ReplayResult,
        replay,
        replay_frames,
        tick_origin,
    )
    from .pacing import PlayOptions, PlayStats, play

__all__ = [
    "RESULT_INPUTS",
    "RESULT_OUTPUTS",
    "PlayOptions",
    "PlayStats",
    "ReplayResult",
    "play",
    "replay",
    "replay_frames",
    "tick_origin",
]

_LAZY = {
    "RESULT_INPUTS": "engine",
    "RESULT_OUTPUTS": "engine",
    "ReplayResult": "engine",
    "replay": "engine",
    "replay_frames": "engine",
    "tick_origin": "engine",
    "PlayOptions": "pacing",
    "PlayStats": "pacing",
    "play": "pacing",
}


def __getattr__(name: str) -> object:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value
