"""Bad timestamps and discontinuities: one leaping frame, pauses, clock resets (issue 23, 2).

Every test would hang or drop most of the log without the timeline checks; the ones that could
hang stop themselves through the progress callback once the ticks exceed what the frames allow.
"""

from __future__ import annotations

import itertools
import tempfile
from pathlib import Path

import numpy as np
import pytest
from replay_traffic import drive_table

from vtms_ecu.model.cooldown import CoolDown
from vtms_ecu.model.network import Model, State
from vtms_ecu.model.params import NODE_INDEX
from vtms_ecu.recordings import Frame, ReadStats, read_frames, table_frames, write_log
from vtms_ecu.replay import replay, replay_frames
from vtms_ecu.service.core import ServiceCore

S = 1_000_000_000
DAY = 86_400 * S


class TickBudget:
    """A progress callback (every 1000 ticks) that fails the test past ``max_ticks``."""

    def __init__(self, max_ticks: int) -> None:
        self.max_ticks, self.calls = max_ticks, 0

    def __call__(self, _done_s: float) -> None:
        self.calls += 1
        assert self.calls * 1000 <= self.max_ticks, "replay ticks beyond what the frames allow"


def inputs(db, duration_s: float = 30.0, start_ns: int = 0, **columns) -> list[Frame]:
    table = drive_table(duration_s)
    for name, value in columns.items():
        table[name] = value
    return table_frames(table, db, start_ns=start_ns)


@pytest.mark.parametrize(
    "leap_ns", [1000 * S, DAY, 1 << 61], ids=["1000 s", "1 day", "bit 61 (63 years)"]
)
def test_one_leaping_timestamp_is_dropped_and_the_rest_replayed(db, vehicle, tmp_path, leap_ns):
    frames = inputs(db)
    i = len(frames) // 2
    frames[i] = frames[i]._replace(t_ns=frames[i].t_ns + leap_ns)
    log = tmp_path / "leap.log"
    write_log(log, frames)
    stats = ReadStats()
    result = replay([log], ServiceCore(db, vehicle), stats=stats, progress=TickBudget(400))
    assert stats.skipped["timestamp leap"] == 1
    assert result.counters["rx.total"] == len(frames) - 1  # nothing else lost
    assert result.ticks == 302  # 30 s on the 100 ms grid, as without the bad frame
    assert result.discontinuities == []


def test_one_timestamp_backwards_is_dropped_and_counted(db):
    frames = inputs(db, 5.0)
    i = len(frames) // 2
    frames[i] = frames[i]._replace(t_ns=frames[i].t_ns - 3 * S)
    stats = ReadStats()
    out = list(_through_reader(frames, stats))
    assert stats.skipped["timestamp backwards"] == 1
    assert len(out) == len(frames) - 1
    assert all(b.t_ns >= a.t_ns for a, b in itertools.pairwise(out))


def _through_reader(frames, stats):
    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / "x.log"
        write_log(log, frames)
        yield from read_frames([log], None, stats)


def test_a_clock_reset_halfway_keeps_both_halves_as_a_discontinuity(db, vehicle, tmp_path):
    # The logger's clock restarted at 0 after 20 s: without the check, the second half went
    # "backwards" and was dropped (or, sorted, merged into the first).
    first, second = inputs(db, 20.0, start_ns=100 * S), inputs(db, 20.0)
    log = tmp_path / "reset.log"
    write_log(log, first + second)
    stats = ReadStats()
    out = list(read_frames([log], None, stats))
    assert len(out) == len(first) + len(second)
    assert [d.kind for d in stats.discontinuities] == ["reset"]
    assert stats.discontinuities[0].index == len(first)
    assert all(b.t_ns >= a.t_ns for a, b in itertools.pairwise(out))
    result = replay([log], ServiceCore(db, vehicle), stats=ReadStats(), progress=TickBudget(600))
    [bridged] = result.discontinuities
    assert bridged.gap_s is None  # a reset: the pause is unknown ...
    assert bridged.action == "restart"  # ... so the model starts again from the sensor
    assert bridged.frame_index == len(first)
    assert result.counters["rx.total"] == len(out)


def test_a_long_pause_is_a_discontinuity_and_costs_no_ticks(db, vehicle, tmp_path):
    # 63 years between two halves (followed by more frames, so not one bad timestamp): the
    # replay used to tick through it (never finished, memory growing).
    first, second = inputs(db, 10.0), inputs(db, 10.0, start_ns=1 << 61)
    log = tmp_path / "pause.log"
    write_log(log, first + second)
    result = replay([log], ServiceCore(db, vehicle), progress=TickBudget(400))
    [bridged] = result.discontinuities
    assert bridged.gap_s == pytest.approx(((1 << 61) - first[-1].t_ns) / S)
    assert bridged.at_s == pytest.approx(10.0)  # the last tick before the pause
    assert result.ticks <= 2 * 102 + 1  # two 10 s halves on the 100 ms grid
    assert result.duration_s == pytest.approx(20.1, abs=0.15)  # ticked time only
    assert result.counters["gap.restart"] == 1  # the engine ran before the pause
    assert np.isfinite(result.table["time_s"]).all()


def _engine_off_then_pause(db, pause_s: float) -> tuple[list[Frame], int]:
    """20 s with the engine off (warm engine after a run), a pause, 20 s more engine off."""
    off = {"engine_speed_rpm": 0.0, "bmep_bar": 0.0, "vehicle_speed_kmh": 0.0}
    off |= {"engine_running": 0.0, "coolant_engine_out_degC": 85.0}
    before = inputs(db, 20.0, **off)
    start = before[-1].t_ns + round(pause_s * S)
    return before + inputs(db, 20.0, start_ns=start, **off), len(before)


def test_a_pause_after_key_off_is_the_exact_cool_down(db, vehicle):
    frames, n_before = _engine_off_then_pause(db, 7200.0)
    core = ServiceCore(db, vehicle)
    core.restore(State.uniform(363.15))  # a warm engine just switched off
    seen: dict[str, State] = {}

    def frames_with_probe():
        for i, f in enumerate(frames):
            if i == n_before:
                seen["before"] = core.model_state  # the state at the last tick before it
            yield f

    result = replay_frames(frames_with_probe(), core, progress=TickBudget(600))
    [bridged] = result.discontinuities
    assert bridged.action == "cool-down"
    assert bridged.gap_s == pytest.approx(7200.0, abs=0.03)  # to the frames' 20 ms grid
    ambient_K = 15.0 + 273.15
    expected = CoolDown(Model(vehicle.thermal)).propagate(seen["before"], bridged.gap_s, ambient_K)
    vb = NODE_INDEX["valve_bridge"]
    # The model continues from the cooled state: the first published valve-bridge value after
    # the pause is within 1 K of it (a few ticks of engine-off model and the DBC resolution)
    # and far from the state before the pause (so the test fails if nothing is propagated).
    t = result.table
    after = t[t["time_s"] > bridged.at_s + 1e-6]
    published = after["ValveBridgeTemp"].iloc[after["ServiceMode"].ne(0).argmax()]
    assert published == pytest.approx(float(expected.temps_K[vb]) - 273.15, abs=1.0)
    assert float(seen["before"].temps_K[vb]) - float(expected.temps_K[vb]) > 10.0
    assert result.counters["gap.cool_down"] == 1


def test_a_pause_shorter_than_the_limit_is_ticked_through(db, vehicle):
    frames, _ = _engine_off_then_pause(db, 5.0)
    result = replay_frames(frames, ServiceCore(db, vehicle))
    assert result.discontinuities == []
    assert result.ticks == pytest.approx((40.0 + 5.0) / 0.1, abs=3)


def test_the_gap_limit_is_configurable(db, vehicle):
    frames, _ = _engine_off_then_pause(db, 5.0)
    result = replay_frames(frames, ServiceCore(db, vehicle), max_gap_s=2.0)
    assert [d.action for d in result.discontinuities] == ["cool-down"]  # engine off before
    with pytest.raises(ValueError, match="max_gap_s"):
        replay_frames(frames, ServiceCore(db, vehicle), max_gap_s=0.0)


def test_fault_statistics_do_not_count_the_pause(db, vehicle):
    frames, _ = _engine_off_then_pause(db, 3600.0)
    core = ServiceCore(db, vehicle)
    replay_frames(frames, core)
    summary = core.diagnostics()
    assert summary["duration_s"] == pytest.approx(40.0, abs=0.5)
    assert sum(summary["mode_s"].values()) == pytest.approx(40.0, abs=0.5)
