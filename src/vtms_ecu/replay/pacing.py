"""Paced replay onto a bus, like can-utils' canplayer and python-can's can.player.

Frame ``i`` is due at ``wall_start + offset_i``, where ``offset_i = (t_i - t_0) / speed`` for a
plain log; the player waits for each deadline with the clock (``idle_until``, absolute) and
never sleeps a relative period, so that waiting errors do not add up: the end of the replay is
late by at most one wait error, whatever the length of the log. Lateness is measured per frame
and reported (like openpilot's rate keeper).

:class:`PlayOptions` bends the schedule as can.player does, still as absolute offsets: ``skip_s``
shortens every pause longer than that to that (can.player ``-s``), ``gap_s`` is the least time
between two frames (``-g``), ``ignore_timestamps`` sends frame after frame ``gap_s`` apart.
A frame older than the one before starts a new pass (the next loop of the same log), due
``gap_s`` after the last frame of the pass before.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from vtms_ecu.recordings.frames import Frame
from vtms_ecu.service.clock import Clock

__all__ = ["PlayOptions", "PlayStats", "play"]

_NS = 1_000_000_000


@dataclass(frozen=True)
class PlayOptions:
    """How the log's times become the send schedule (see the module docstring)."""

    speed: float = 1.0
    gap_s: float = 0.0
    skip_s: float | None = None
    ignore_timestamps: bool = False

    def __post_init__(self) -> None:
        if not self.speed > 0:
            raise ValueError(f"speed must be positive, got {self.speed!r}")
        if not self.gap_s >= 0:
            raise ValueError(f"gap must be >= 0 s, got {self.gap_s!r}")
        if self.skip_s is not None and not self.skip_s > 0:
            raise ValueError(f"skip must be positive, got {self.skip_s!r}")


@dataclass
class PlayStats:
    frames: int = 0
    send_errors: int = 0
    log_span_ns: int = 0  # last minus first frame time in the log (one pass)
    wall_span_ns: int = 0  # time from the first to the last send, on the clock
    max_late_ns: int = 0  # worst lateness of a send against its deadline
    speed: float = 1.0
    planned_span_ns: int = 0  # the schedule's offset of the last frame sent
    passes: int = 0  # passes through the log (loops)

    @property
    def drift(self) -> float:
        """Relative error of the replay's duration against the schedule's."""
        planned = self.planned_span_ns or round(self.log_span_ns / self.speed)
        if not planned:
            return 0.0
        return self.wall_span_ns / planned - 1.0


class _Schedule:
    """Log times -> absolute offsets from the start of the replay [ns]."""

    def __init__(self, options: PlayOptions) -> None:
        self.o = options
        self.gap_ns = round(options.gap_s * _NS)
        self.skip_ns = None if options.skip_s is None else round(options.skip_s * _NS)
        self.prev_t: int | None = None
        self.prev_off = 0
        self.base = 0  # offset of this pass's first frame
        self.t0 = 0  # log time of this pass's first frame
        self.shift = 0  # wall time taken out (skip) or put in (gap) within this pass [ns]
        self.passes = 0

    def offset(self, t_ns: int) -> int:
        if self.prev_t is None or t_ns < self.prev_t:  # first frame, or a new pass
            self.base = 0 if self.prev_t is None else self.prev_off + self.gap_ns
            self.t0, self.shift, self.passes = t_ns, 0, self.passes + 1
            off = self.base
        elif self.o.ignore_timestamps:
            off = self.prev_off + self.gap_ns
        else:
            off = self.base + round((t_ns - self.t0) / self.o.speed) + self.shift
            pause = off - self.prev_off
            if self.skip_ns is not None and pause > self.skip_ns:
                self.shift -= pause - self.skip_ns
                off = self.prev_off + self.skip_ns
            if off - self.prev_off < self.gap_ns:
                self.shift += self.gap_ns - (off - self.prev_off)
                off = self.prev_off + self.gap_ns
        self.prev_t, self.prev_off = t_ns, off
        return off


def play(
    frames: Iterable[Frame],
    send: Callable[[Frame], None],
    clock: Clock,
    speed: float = 1.0,
    stop: threading.Event | None = None,
    options: PlayOptions | None = None,
) -> PlayStats:
    """Send ``frames`` through ``send`` on the schedule of ``options`` (default: the log's
    times scaled by 1/``speed``).

    ``send`` errors (OSError, python-can's CanError) are counted, not fatal. With a stop event
    set, returns after the frame being waited for.
    """
    opts = options if options is not None else PlayOptions(speed=speed)
    schedule = _Schedule(opts)
    stats = PlayStats(speed=opts.speed)
    start_wall: int | None = None
    last_sent = 0
    for frame in frames:
        if stop is not None and stop.is_set():
            break
        offset = schedule.offset(frame.t_ns)
        if start_wall is None:
            start_wall = clock.now_ns()
        due = start_wall + offset
        while clock.now_ns() < due:
            clock.idle_until(due, stop)
            if stop is not None and stop.is_set():
                return stats
        now = clock.now_ns()
        stats.max_late_ns = max(stats.max_late_ns, now - due)
        try:
            send(frame)
        except Exception:  # python-can's CanError and OSError: count, keep the schedule
            stats.send_errors += 1
        stats.frames += 1
        last_sent = now
        stats.log_span_ns = max(stats.log_span_ns, frame.t_ns - schedule.t0)
        stats.planned_span_ns = offset
        stats.passes = schedule.passes
    stats.wall_span_ns = last_sent - (start_wall or 0)
    return stats
