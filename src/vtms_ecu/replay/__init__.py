"""Replay of recorded CAN logs: through the service core as fast as possible, or onto a bus.

* :func:`~.engine.replay` feeds the frames of one or more logs to the same
  :class:`~vtms_ecu.service.core.ServiceCore` the daemon runs, ticking on the core's period grid
  with the clock driven by the frame timestamps; one result row per publish tick.
* :func:`~.pacing.play` sends the frames of a log onto a bus on an absolute schedule
  (canplayer's job), at a chosen speed.
"""

from __future__ import annotations

from .engine import RESULT_INPUTS, RESULT_OUTPUTS, ReplayResult, replay, replay_frames, tick_origin
from .pacing import PlayStats, play

__all__ = [
    "RESULT_INPUTS",
    "RESULT_OUTPUTS",
    "PlayStats",
    "ReplayResult",
    "play",
    "replay",
    "replay_frames",
    "tick_origin",
]
