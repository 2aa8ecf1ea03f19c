"""drive_frames across a pause: the ticks are bounded by the frames (issue 23, 2)."""

from __future__ import annotations

from service_frames import MS, InputFrames

from vtms_ecu.service.core import ServiceCore, drive_frames

S = 1000 * MS
DAY = 86_400 * S


def test_a_day_without_frames_costs_no_ticks(db, vehicle) -> None:
    feed = InputFrames(db)
    frames = feed.nominal(0, 2 * S) + [(m, t + DAY) for m, t in feed.nominal(0, 2 * S)]
    core = ServiceCore(db, vehicle)
    ticks = list(drive_frames(core, frames, start_ns=0))
    assert len(ticks) <= 2 * 21 + 1  # two 2 s stretches on the 100 ms grid
    assert ticks[-1][0] >= DAY
    assert core.counters()["gap.restart"] == 1


def test_a_pause_below_the_limit_is_ticked_through(db, vehicle) -> None:
    feed = InputFrames(db)
    frames = feed.nominal(0, 2 * S) + [(m, t + 5 * S) for m, t in feed.nominal(0, 2 * S)]
    core = ServiceCore(db, vehicle)
    ticks = list(drive_frames(core, frames, start_ns=0))
    assert len(ticks) == 71  # 0 .. 7.0 s every 100 ms: the pause is ticked (inputs time out)
    assert core.counters()["gap.restart"] == 0
