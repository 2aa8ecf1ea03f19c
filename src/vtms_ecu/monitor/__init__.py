"""A live view of the service's outputs on any bus, decoded with the DBC.

* :class:`~.state.OutputMonitor`: frames in, a :class:`~.state.Snapshot` out (pure, time as
  data): temperatures with qualifier and sigma, the other output signals by name, frame rates,
  E2E rejections, histories for the sparklines;
* :mod:`~.render`: a snapshot as the lines of a screen of a given size, or one plain line;
* :mod:`~.terminal`: the screen itself (plain ANSI) and the plain-line output.

``vtms-ecu monitor`` and ``vtms-ecu demo`` show the same view.
"""

from __future__ import annotations

from .render import plain_line, screen, sparkline
from .state import MessageRow, OutputMonitor, SignalRow, Snapshot, TempRow
from .terminal import LiveScreen, PlainLines, is_terminal

__all__ = [
    "LiveScreen",
    "MessageRow",
    "OutputMonitor",
    "PlainLines",
    "SignalRow",
    "Snapshot",
    "TempRow",
    "is_terminal",
    "plain_line",
    "screen",
    "sparkline",
]
