"""The start decision and the convergence that ends a start."""

from __future__ import annotations

import numpy as np
import pytest

from vtms_ecu.canio.faults import FaultFlag, Qualifier, ServiceMode
from vtms_ecu.model.network import Inputs
from vtms_ecu.model.params import ENGINE_OUTLET
from vtms_ecu.persistence.fileformat import Decoded, LoadStatus, decode, encode
from vtms_ecu.persistence.runtime import StartGate
from vtms_ecu.persistence.warmstart import StartKind, StartParams, plan_start

from .conftest import AMBIENT_K, stored

NS = 1_000_000_000
SAVED_NS = 1_765_000_000 * NS
IDLE = Inputs(800 * np.pi / 30, 0.5e5, 0.0, AMBIENT_K, True)  # 800 rpm, light load
ENGINE_OFF = Inputs(0.0, 0.0, 0.0, AMBIENT_K, False)


def _decoded(vehicle, state) -> Decoded:
    data = encode(stored(vehicle, state, SAVED_NS))
    return decode(data, vehicle_id=vehicle.id, vehicle_digest=vehicle.digest, now_wall_ns=None)


def _run(model, gate, state, inputs, seconds, dt_s=0.1):
    for _ in range(round(seconds / dt_s)):
        after, _ = model.step(state, inputs, dt_s)
        gate.step(state, after, inputs, dt_s)
        state = after
    return state


@pytest.mark.parametrize("soak_s", [1800.0, 7200.0, 43200.0])
def test_plausible_restore_is_warm_and_uses_the_propagation(vehicle, cooldown, hot_state, soak_s):
    expected = cooldown.propagate(hot_state, soak_s, AMBIENT_K)
    # The sensor reads the cool-down's outlet temperature plus a sensor error within the band.
    measured = float(expected.temps_K[ENGINE_OUTLET]) + 3.0
    plan = plan_start(
        cooldown, _decoded(vehicle, hot_state), SAVED_NS + int(soak_s * NS), measured, AMBIENT_K
    )
    assert plan.kind is StartKind.WARM and not plan.untrusted
    assert np.array_equal(plan.state.temps_K, expected.temps_K)
    assert plan.elapsed_s == pytest.approx(soak_s)
    assert "warm" in plan.log_line() and "soak" in plan.log_line()


def test_block_heater_is_detected_and_reinitialised(vehicle, model, cooldown, hot_state):
    soak_s = 12 * 3600.0
    heated = 273.15 + 60.0  # the cool-down allows ~20 degC after 12 h; the heater held 60
    plan = plan_start(
        cooldown, _decoded(vehicle, hot_state), SAVED_NS + int(soak_s * NS), heated, AMBIENT_K
    )
    assert plan.kind is StartKind.REINIT and plan.untrusted
    assert "warmer" in plan.reason and "block heater" in plan.reason
    assert plan.state.temps_K[ENGINE_OUTLET] == heated
    assert plan.predicted_coolant_K is not None and plan.predicted_coolant_K < AMBIENT_K + 1.0

    gate = StartGate(model, plan)
    assert gate.fault == FaultFlag.RESTORED_STATE_UNTRUSTED
    assert gate.min_qualifier == Qualifier.DEGRADED and gate.mode == ServiceMode.DEGRADED
    state = _run(model, gate, plan.state, ENGINE_OFF, 120.0)
    assert not gate.complete  # no flow: the head and the valve bridge remain unknown
    _run(model, gate, state, IDLE, 120.0)
    assert gate.complete  # the pump mixes the coolant, the metal follows within a minute
    assert gate.fault == FaultFlag(0) and gate.min_qualifier == Qualifier.VALID
    assert gate.mode is None


def test_colder_than_the_cool_down_allows_is_reinitialised(vehicle, cooldown, hot_state):
    # Saved 10 min ago by the clock, yet the coolant is at ambient: the soak was longer.
    plan = plan_start(
        cooldown, _decoded(vehicle, hot_state), SAVED_NS + 600 * NS, AMBIENT_K, AMBIENT_K
    )
    assert plan.kind is StartKind.REINIT and "colder" in plan.reason
    assert np.allclose(plan.state.temps_K, AMBIENT_K)


def test_band_is_a_parameter(vehicle, cooldown, hot_state):
    expected = cooldown.propagate(hot_state, 1800.0, AMBIENT_K)
    measured = float(expected.temps_K[ENGINE_OUTLET]) + 3.0
    tight = StartParams(plausible_band_K=2.0)
    plan = plan_start(
        cooldown, _decoded(vehicle, hot_state), SAVED_NS + 1800 * NS, measured, AMBIENT_K, tight
    )
    assert plan.kind is StartKind.REINIT


def test_soak_ambient_is_the_mean_of_both_ends(vehicle, cooldown, hot_state):
    now_ambient = AMBIENT_K - 10.0
    mean = AMBIENT_K - 5.0
    measured = float(cooldown.propagate(hot_state, 7200.0, mean).temps_K[ENGINE_OUTLET])
    plan = plan_start(
        cooldown, _decoded(vehicle, hot_state), SAVED_NS + 7200 * NS, measured, now_ambient
    )
    assert plan.kind is StartKind.WARM
    assert plan.temp_ambient_K == pytest.approx(mean)


def test_no_coolant_measurement_takes_the_stored_state_unchecked(
    vehicle, model, cooldown, hot_state
):
    plan = plan_start(cooldown, _decoded(vehicle, hot_state), SAVED_NS + 600 * NS, None, None)
    assert plan.kind is StartKind.UNCHECKED and plan.untrusted
    expected = cooldown.propagate(hot_state, 600.0, AMBIENT_K)  # toward the stored ambient
    assert np.array_equal(plan.state.temps_K, expected.temps_K)
    assert StartGate(model, plan).fault == FaultFlag.RESTORED_STATE_UNTRUSTED


@pytest.mark.parametrize(
    "status", [LoadStatus.MISSING, LoadStatus.CORRUPT, LoadStatus.FUTURE_DATED]
)
def test_no_usable_file_is_a_cold_start_in_init(model, cooldown, status):
    coolant = 273.15 + 55.0
    plan = plan_start(cooldown, Decoded(status, "x"), SAVED_NS, coolant, AMBIENT_K)
    assert plan.kind is StartKind.COLD and not plan.untrusted
    assert plan.state.temps_K[ENGINE_OUTLET] == coolant
    gate = StartGate(model, plan)
    assert gate.mode == ServiceMode.INIT and gate.min_qualifier == Qualifier.NOT_AVAILABLE
    assert gate.fault == FaultFlag(0)
    _run(model, gate, plan.state, IDLE, 120.0)
    assert gate.complete and gate.mode is None


def test_cold_start_of_a_soaked_engine_is_complete_at_once(model, cooldown):
    plan = plan_start(cooldown, None, SAVED_NS, AMBIENT_K + 0.5, AMBIENT_K)
    assert plan.kind is StartKind.COLD
    assert StartGate(model, plan).complete


def test_nothing_measured_is_not_a_crash(model, cooldown):
    plan = plan_start(cooldown, None, SAVED_NS, float("nan"), None)
    assert plan.kind is StartKind.COLD and np.all(np.isfinite(plan.state.temps_K))
    assert not StartGate(model, plan).complete
