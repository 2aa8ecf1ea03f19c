"""Saving as the service does it, and continuity across a stop and a resume."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vtms_ecu.model.network import Inputs, State
from vtms_ecu.model.params import ENGINE_OUTLET, HEAD_JACKET, OIL, VALVE_BRIDGE
from vtms_ecu.offline import cycle_trace
from vtms_ecu.persistence.fileformat import LoadStatus
from vtms_ecu.persistence.runtime import StatePersistence
from vtms_ecu.persistence.warmstart import StartKind

from .conftest import AMBIENT_K

NS = 1_000_000_000
PUBLISHED_NODES = (HEAD_JACKET, VALVE_BRIDGE, ENGINE_OUTLET, OIL)
WALL0_NS = 1_765_000_000 * NS


def _persistence(path, vehicle, model, **kw):
    return StatePersistence(path, model, vehicle_id=vehicle.id, vehicle_digest=vehicle.digest, **kw)


def test_the_file_is_replaced_before_it_is_one_period_old(tmp_path, vehicle, model, hot_state):
    p = _persistence(tmp_path / "s.json", vehicle, model, save_period_s=10.0, background=False)
    saved = [
        t_s
        for t_s in np.arange(0.0, 60.0, 0.1)
        if p.tick(round(t_s * NS), WALL0_NS + round(t_s * NS), hot_state, AMBIENT_K)
    ]
    # 100 ms ticks and a 50 ms write budget: each save is taken on the last tick whose write
    # still ends within the period of the one before (9.9 s apart), never more often.
    assert saved == pytest.approx([0.0, 9.9, 19.8, 29.7, 39.6, 49.5, 59.4])
    assert p.counters.saves == 7 and p.counters.failures == 0
    doc = json.loads((tmp_path / "s.json").read_bytes())
    assert doc["sequence"] == 7 and doc["saved_wall_time_ns"] == WALL0_NS + round(59.4 * NS)


def test_background_writer_and_final_save_on_close(tmp_path, vehicle, model, hot_state):
    path = tmp_path / "s.json"
    p = _persistence(path, vehicle, model, save_period_s=1.0)
    for k in range(50):
        p.tick(k * NS // 10, WALL0_NS + k * NS // 10, hot_state, AMBIENT_K)
    p.close(WALL0_NS + 6 * NS, hot_state, AMBIENT_K, {"k": 1})
    doc = json.loads(path.read_bytes())
    assert doc["saved_wall_time_ns"] == WALL0_NS + 6 * NS and doc["supervision"] == {"k": 1}
    # 6 periodic (0.9 s apart: a tick and the write budget before the period ends), 1 final
    assert p.counters.saves + p.counters.replaced == 7
    assert p.counters.failures == 0


def test_sequence_continues_across_runs(tmp_path, vehicle, model, hot_state):
    path = tmp_path / "s.json"
    first = _persistence(path, vehicle, model, background=False)
    first.tick(0, WALL0_NS, hot_state, AMBIENT_K)
    first.close(WALL0_NS + NS, hot_state, AMBIENT_K)
    second = _persistence(path, vehicle, model, background=False)
    assert second.load(WALL0_NS + 2 * NS).status is LoadStatus.OK
    second.tick(0, WALL0_NS + 3 * NS, hot_state, AMBIENT_K)
    assert json.loads(path.read_bytes())["sequence"] == 3


def test_write_failure_is_counted_not_raised(tmp_path, vehicle, model, hot_state, caplog):
    p = _persistence(tmp_path / "gone" / "s.json", vehicle, model, background=False)
    for k in range(3):
        p.tick(k * 20 * NS, WALL0_NS + k * 20 * NS, hot_state, AMBIENT_K)
    assert p.counters.failures == 3 and p.counters.saves == 0
    assert 1 <= len(caplog.records) <= 3  # logged, at most once a second per cause


def test_non_finite_state_is_never_saved(tmp_path, vehicle, model, hot_state):
    path = tmp_path / "s.json"
    p = _persistence(path, vehicle, model, background=False)
    bad = hot_state._replace(x=hot_state.x * np.nan)
    assert not p.tick(0, WALL0_NS, bad, AMBIENT_K)
    assert p.counters.failures == 1 and not path.exists()


def _drive(vehicle):
    trace = cycle_trace(vehicle, "wltc", AMBIENT_K)
    return [
        Inputs(
            float(trace.engine_speed_rad_s[i]),
            float(trace.bmep_Pa[i]),
            float(trace.vehicle_speed_m_s[i]),
            AMBIENT_K,
            bool(trace.engine_running[i]),
        )
        for i in range(len(trace.time_s))
    ]


@pytest.mark.parametrize("gap_s", [0.0])
def test_stop_and_resume_at_once_is_continuous(tmp_path, vehicle, model, gap_s):
    """A drive stopped mid-way (state saved) and resumed at once tracks the run that went on."""
    inputs = _drive(vehicle)
    dt_s, stop_s = 0.5, 900
    steps_per_s = round(1 / dt_s)
    state = State.uniform(AMBIENT_K)
    reference = []
    for inp in inputs[:-1]:
        for _ in range(steps_per_s):
            state, _ = model.step(state, inp, dt_s)
        reference.append(state)

    path = tmp_path / "s.json"
    at_stop = reference[stop_s - 1]
    p = _persistence(path, vehicle, model, background=False)
    p.tick(0, WALL0_NS, at_stop, AMBIENT_K)
    p.close()
    resumed = _persistence(path, vehicle, model, background=False)
    assert resumed.load(WALL0_NS + round(gap_s * NS)).usable
    # The sensor reads what the uninterrupted engine does when the service is back.
    back_at = stop_s - 1 + round(gap_s)
    measured = float(reference[back_at].temps_K[ENGINE_OUTLET])
    plan = resumed.plan(WALL0_NS + round(gap_s * NS), measured, AMBIENT_K)
    assert plan.kind is StartKind.WARM
    assert plan.uncertainty_K == resumed.params.sensor_tolerance_K  # trusted as measured

    state = plan.state
    worst = 0.0
    for k in range(back_at + 1, len(reference)):
        for _ in range(steps_per_s):
            state, _ = model.step(state, inputs[k], dt_s)
        diff = state.temps_K[list(PUBLISHED_NODES)] - reference[k].temps_K[list(PUBLISHED_NODES)]
        worst = max(worst, float(np.abs(diff).max()))
    # Issue 6: within 0.3 K of the uninterrupted run. With no gap the file round trip is
    # exact (shortest round-trip floats), so the runs are identical. (A gap of real seconds
    # is propagated with the engine off while it may have run on: that difference is
    # physics, quantified by `vtms-ecu bench persistence`, not a persistence error.)
    assert worst <= 0.3
    assert worst == 0.0
