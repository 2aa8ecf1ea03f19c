"""The start decision, its uncertainty, and how fast the observer forgets it."""

from __future__ import annotations

import numpy as np
import pytest

from vtms_ecu.model.network import Inputs
from vtms_ecu.model.observer import Observer
from vtms_ecu.model.params import ENGINE_OUTLET, VALVE_BRIDGE
from vtms_ecu.model.uncertainty import OUTPUT_NODES
from vtms_ecu.persistence.fileformat import Decoded, LoadStatus, decode, encode
from vtms_ecu.persistence.warmstart import StartKind, StartParams, plan_start, recheck
from vtms_ecu.supervision.sigma import OutputSigmas, SigmaRule
from vtms_ecu.vehicle import load_vehicle

from .conftest import AMBIENT_K, stored

NS = 1_000_000_000
SAVED_NS = 1_765_000_000 * NS
IDLE = Inputs(800 * np.pi / 30, 0.5e5, 0.0, AMBIENT_K, True)  # 800 rpm, light load
ENGINE_OFF = Inputs(0.0, 0.0, 0.0, AMBIENT_K, False)


def _decoded(vehicle, state) -> Decoded:
    data = encode(stored(vehicle, state, SAVED_NS))
    return decode(data, vehicle_id=vehicle.id, vehicle_digest=vehicle.digest, now_wall_ns=None)


#: The reference vehicle's parameter priors, structure error and sigma limits: the sigma the
#: service publishes and the rule it is judged by.
UNCERTAINTY = load_vehicle().uncertainty


def _observer(model, plan):
    obs = Observer(model, uncertainty=UNCERTAINTY)
    obs.reset(std_K=np.array(plan.std_K), exact=True)
    return obs


def _run(obs, state, inputs, seconds, dt_s=0.1):
    """Observe ``seconds`` with the sensor reading what the model predicts (the covariance
    does not depend on the values); returns the state and whether the start's uncertainty is
    gone from every output (ServiceCore.converged: the filter's own 1-sigma of each output's
    node within its limit)."""
    for _ in range(round(seconds / dt_s)):
        predicted, _ = obs.model.step(state, inputs, dt_s)
        state = obs.step(state, inputs, dt_s, float(predicted.temps_K[ENGINE_OUTLET])).state
    std = obs.std_K
    own = OutputSigmas(*(float(std[n]) for n in OUTPUT_NODES))
    return state, SigmaRule.from_limits(UNCERTAINTY.limits_K).within(own).all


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

    # Every node but the measured one is uncertain by at least the gap to the cool-down.
    gap = heated - plan.predicted_coolant_K
    assert plan.std_K[ENGINE_OUTLET] == 1.0
    assert min(np.delete(plan.std_K, ENGINE_OUTLET)) >= gap

    obs = _observer(model, plan)
    state, converged = _run(obs, plan.state, ENGINE_OFF, 120.0)
    assert not converged  # no flow: the head and the valve bridge remain unknown
    _, converged = _run(obs, state, IDLE, 120.0)
    assert converged  # the pump mixes the coolant, the metal follows within two minutes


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
    assert plan.heat_bias == 0.0  # the conftest's file is a version-2 one without a bias


@pytest.mark.parametrize(
    "status", [LoadStatus.MISSING, LoadStatus.CORRUPT, LoadStatus.FUTURE_DATED]
)
def test_no_usable_file_is_a_cold_start_in_init(model, cooldown, status):
    coolant = 273.15 + 55.0
    plan = plan_start(cooldown, Decoded(status, "x"), SAVED_NS, coolant, AMBIENT_K)
    assert plan.kind is StartKind.COLD
    # A first start is no fault; a file that was there but unusable is reported meanwhile.
    assert plan.untrusted is (status is not LoadStatus.MISSING)
    assert plan.state.temps_K[ENGINE_OUTLET] == coolant
    obs = _observer(model, plan)
    _, converged = _run(obs, plan.state, IDLE, 0.1)
    assert not converged  # 35 K of excess over ambient: the head is not known at once
    _, converged = _run(obs, plan.state, IDLE, 120.0)
    assert converged


def test_cold_start_of_a_soaked_engine_is_converged_at_once(model, cooldown):
    plan = plan_start(cooldown, None, SAVED_NS, AMBIENT_K + 0.5, AMBIENT_K)
    assert plan.kind is StartKind.COLD
    _, converged = _run(_observer(model, plan), plan.state, ENGINE_OFF, 0.1)
    assert converged


def test_nothing_measured_is_not_a_crash(model, cooldown):
    plan = plan_start(cooldown, None, SAVED_NS, float("nan"), None)
    assert plan.kind is StartKind.COLD and np.all(np.isfinite(plan.state.temps_K))
    assert plan.uncertainty_K >= 50.0


def test_a_running_engine_puts_the_metal_halfway_to_its_lead(model, cooldown):
    coolant = AMBIENT_K + 68.0
    load = Inputs(2000 * np.pi / 30, 8.0e5, 80 / 3.6, AMBIENT_K, True)
    still = plan_start(cooldown, None, SAVED_NS, coolant, AMBIENT_K)
    running = plan_start(cooldown, None, SAVED_NS, coolant, AMBIENT_K, running=load)
    vb_still = still.state.temps_K[VALVE_BRIDGE]
    vb_running = running.state.temps_K[VALVE_BRIDGE]
    # At 2000 rpm and 8 bar the valve bridge leads the coolant by some 90 K: the start puts
    # it halfway (45 K above), uncertain by the spread of a uniform between 0 and 90 K.
    assert 30.0 < vb_running - coolant < 60.0
    assert vb_still <= coolant
    lead = 2.0 * (vb_running - coolant)
    assert running.std_K[VALVE_BRIDGE] == pytest.approx(lead / np.sqrt(12.0) + 1.0)
    assert "engine runs" in running.reason


def test_a_restart_while_the_engine_runs_is_halfway_to_running_on(
    vehicle, model, cooldown, hot_state
):
    # Saved 10 s ago: the cool-down and running on at the operating point of now both fit
    # the coolant reading (the outlet moves little in 10 s; the metal moves a lot).
    load = Inputs(2000 * np.pi / 30, 8.0e5, 80 / 3.6, AMBIENT_K, True)
    now = SAVED_NS + 10 * NS
    measured = float(hot_state.temps_K[ENGINE_OUTLET])
    decoded = _decoded(vehicle, hot_state)  # saved with the engine standing
    off = plan_start(cooldown, decoded, now, measured, AMBIENT_K)
    on = plan_start(cooldown, decoded, now, measured, AMBIENT_K, running=load)
    assert off.kind is on.kind is StartKind.WARM and not on.untrusted
    assert set(off.std_K) == {1.0}  # the engine stands and stood: the cool-down happened
    predicted = cooldown.propagate(hot_state, 10.0, AMBIENT_K).temps_K
    ran_on = hot_state
    for _ in range(10):
        ran_on, _ = model.step(ran_on, load, 1.0)
    assert np.allclose(on.state.temps_K, 0.5 * (predicted + ran_on.temps_K))
    spread = np.abs(ran_on.temps_K - predicted)
    assert spread[VALVE_BRIDGE] > 5.0  # the case is not trivial
    assert np.allclose(on.std_K, spread / np.sqrt(12.0) + 1.0)
    assert "run on" in on.reason


def test_a_late_coolant_value_rechecks_an_unchecked_start(vehicle, cooldown, hot_state):
    plan = plan_start(cooldown, _decoded(vehicle, hot_state), SAVED_NS + 600 * NS, None, None)
    assert plan.kind is StartKind.UNCHECKED
    model_out = float(plan.state.temps_K[ENGINE_OUTLET])
    confirmed = recheck(cooldown, plan, plan.state, model_out + 2.0, AMBIENT_K)
    assert confirmed.kind is StartKind.WARM and not confirmed.untrusted
    assert confirmed.state is plan.state and "re-checked" in confirmed.reason
    refuted = recheck(cooldown, plan, plan.state, model_out - 30.0, AMBIENT_K)
    assert refuted.kind is StartKind.REINIT and refuted.untrusted
    assert refuted.state.temps_K[ENGINE_OUTLET] == model_out - 30.0
