"""Clocks the daemon's shell runs on: monotonic live, fake (discrete events) in tests and demo.

The shell asks a clock three things: the time (``now_ns``), how long it may block on the bus
before a deadline (``recv_timeout_s``), and to pass the time when there is nothing left to
receive before a deadline (``idle_until``). A live clock blocks on the bus and sleeps; the fake
clock never blocks: it jumps to the next scheduled event or to the deadline. Replay
(`vtms_ecu.replay`) drives the service core by the frames' timestamps instead.
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
from collections.abc import Callable
from typing import Protocol

__all__ = ["Clock", "FakeClock", "MonotonicClock"]

_NS = 1_000_000_000
#: The live clock sleeps in slices of at most this, so that a stop request is seen quickly.
_SLEEP_SLICE_S = 0.05


class Clock(Protocol):
    def now_ns(self) -> int: ...

    def recv_timeout_s(self, deadline_ns: int) -> float: ...

    def idle_until(self, deadline_ns: int, stop: threading.Event | None = None) -> None: ...


class MonotonicClock:
    """The system's monotonic clock (``time.monotonic_ns``)."""

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def recv_timeout_s(self, deadline_ns: int) -> float:
        return max(deadline_ns - time.monotonic_ns(), 0) / _NS

    def idle_until(self, deadline_ns: int, stop: threading.Event | None = None) -> None:
        """Sleep until the deadline (absolute), in slices, returning early on ``stop``."""
        while stop is None or not stop.is_set():
            remaining_s = (deadline_ns - time.monotonic_ns()) / _NS
            if remaining_s <= 0:
                return
            time.sleep(min(remaining_s, _SLEEP_SLICE_S))


class FakeClock:
    """A clock that moves only when told to, with events scheduled at absolute times.

    ``idle_until(deadline)`` runs the earliest event due at or before the deadline (time jumps
    to it) and returns, so that the caller can receive what the event sent; with no event due
    it jumps to the deadline. Events at the same time run in the order they were scheduled.
    ``on_advance(t_from_ns, t_to_ns)``, if given, is called before each jump (the demo paces
    the simulated time against the wall clock there).
    """

    def __init__(
        self, start_ns: int = 0, on_advance: Callable[[int, int], None] | None = None
    ) -> None:
        self._now_ns = start_ns
        self._events: list[tuple[int, int, Callable[[], None]]] = []
        self._order = itertools.count()
        self._on_advance = on_advance

    def now_ns(self) -> int:
        return self._now_ns

    def recv_timeout_s(self, deadline_ns: int) -> float:
        return 0.0

    def call_at(self, t_ns: int, fn: Callable[[], None]) -> None:
        """Run ``fn`` when the clock passes ``t_ns`` (at once on the next idle if in the past)."""
        heapq.heappush(self._events, (t_ns, next(self._order), fn))

    def advance(self, dt_ns: int) -> None:
        """Move the time forward by ``dt_ns`` without running events."""
        if dt_ns < 0:
            raise ValueError("a clock does not go backwards")
        self._jump(self._now_ns + dt_ns)

    def idle_until(self, deadline_ns: int, stop: threading.Event | None = None) -> None:
        if self._events and self._events[0][0] <= deadline_ns:
            t_ns, _, fn = heapq.heappop(self._events)
            self._jump(max(t_ns, self._now_ns))
            fn()
        elif deadline_ns > self._now_ns:
            self._jump(deadline_ns)

    def _jump(self, t_ns: int) -> None:
        if t_ns != self._now_ns and self._on_advance is not None:
            self._on_advance(self._now_ns, t_ns)
        self._now_ns = t_ns
