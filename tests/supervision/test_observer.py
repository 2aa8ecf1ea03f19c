"""The state correction: linearisation, convergence, gating, open loop, re-initialisation."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vtms_ecu.model.network import Inputs, Model, State
from vtms_ecu.model.observer import Observer, ObserverParams, reinitialise
from vtms_ecu.model.params import ENGINE_OUTLET, HEAD_JACKET, RADIATOR, VALVE_BRIDGE
from vtms_ecu.vehicle import load_vehicle

DT = 0.1
LOAD = Inputs(250.0, 8.0e5, 25.0, 288.15, True)


@pytest.fixture(scope="module")
def model() -> Model:
    return Model(load_vehicle().thermal)


def warm_state(model: Model, seconds: float = 300.0) -> State:
    state = State.uniform(288.15)
    for _ in range(round(seconds / DT)):
        state, _ = model.step(state, LOAD, DT)
    return state


def test_jacobian_predicts_the_response_to_a_small_perturbation(model: Model) -> None:
    state = warm_state(model, 120.0)
    observer = Observer(model)
    base, _ = model.step(state, LOAD, DT)
    f = observer._jacobian(state, LOAD, DT, base)[:12, :12]
    v = np.random.default_rng(1).normal(0.0, 0.2, 12)
    moved, _ = model.step(State(np.append(state.temps_K + v, 1.0), *state[1:]), LOAD, DT)
    predicted = base.temps_K + f @ v
    # The step is affine in the temperatures except for the thermostat and friction (both
    # smooth): a 0.2 K perturbation is predicted to well within 1 mK.
    assert np.max(np.abs(moved.temps_K - predicted)) < 1e-3


def test_without_a_measurement_it_is_the_model(model: Model) -> None:
    state = warm_state(model, 60.0)
    observer = Observer(model)
    out = observer.step(state, LOAD, DT, None)
    plain, _ = model.step(state, LOAD, DT)
    np.testing.assert_array_equal(out.state.x, plain.x)
    assert not out.corrected
    assert out.correction_J == 0.0


def test_it_corrects_a_wrong_model_from_the_one_sensor(model: Model) -> None:
    params = load_vehicle().thermal
    truth_model = Model(
        dataclasses.replace(
            params,
            heat_input=dataclasses.replace(params.heat_input, scale=params.heat_input.scale * 1.3),
        )
    )
    truth = estimate = open_loop = State.uniform(288.15)
    observer = Observer(model)
    err_obs, err_open = [], []
    for k in range(round(900 / DT)):
        truth, _ = truth_model.step(truth, LOAD, DT)
        open_loop, _ = model.step(open_loop, LOAD, DT)
        estimate = observer.step(estimate, LOAD, DT, float(truth.temps_K[ENGINE_OUTLET])).state
        if k * DT >= 600.0:
            err_obs.append(estimate.temps_K - truth.temps_K)
            err_open.append(open_loop.temps_K - truth.temps_K)
    obs, opn = np.abs(np.array(err_obs)).mean(axis=0), np.abs(np.array(err_open)).mean(axis=0)
    for node in (VALVE_BRIDGE, HEAD_JACKET, ENGINE_OUTLET):
        assert obs[node] < 0.3 * opn[node], (node, obs[node], opn[node])
    assert observer.theta > 0.1  # it found the missing heat (30 % of the true wall heat)


def test_an_inconsistent_measurement_is_not_used(model: Model) -> None:
    state = warm_state(model, 60.0)
    observer = Observer(model)
    out = observer.step(state, LOAD, DT, float(state.temps_K[ENGINE_OUTLET]) + 50.0)
    plain, _ = model.step(state, LOAD, DT)
    assert not out.corrected
    assert observer.rejected == 1
    np.testing.assert_array_equal(out.state.x, plain.x)


def test_the_correction_reports_the_heat_it_added(model: Model) -> None:
    state = warm_state(model, 60.0)
    observer = Observer(model, ObserverParams(estimate_heat_bias=False))
    plain, _ = model.step(state, LOAD, DT)
    out = observer.step(state, LOAD, DT, float(plain.temps_K[ENGINE_OUTLET]) + 1.0)
    assert out.corrected
    c = np.array(load_vehicle().thermal.capacity_J_per_K)
    assert out.correction_J == pytest.approx(float(c @ (out.state.temps_K - plain.temps_K)))
    assert out.state.temps_K[ENGINE_OUTLET] > plain.temps_K[ENGINE_OUTLET]


def test_covariance_stays_bounded_open_loop(model: Model) -> None:
    observer = Observer(model, ObserverParams(max_std_K=10.0))
    state = State.uniform(288.15)
    for _ in range(3000):
        state = observer.step(state, LOAD, 1.0, None).state
    assert np.all(observer.std_K <= 10.0 + 1e-9)


def test_reinitialise_keeps_the_shape_of_the_state(model: Model) -> None:
    state = warm_state(model, 120.0)
    temps = state.temps_K
    new = reinitialise(state, float(temps[ENGINE_OUTLET]) + 7.0)
    assert new.temps_K[ENGINE_OUTLET] == pytest.approx(temps[ENGINE_OUTLET] + 7.0)
    assert new.temps_K[VALVE_BRIDGE] - new.temps_K[ENGINE_OUTLET] == pytest.approx(
        temps[VALVE_BRIDGE] - temps[ENGINE_OUTLET]
    )
    assert new.temps_K[RADIATOR] == temps[RADIATOR]
    broken = State(np.full(13, np.nan), np.nan, 0.0)
    np.testing.assert_array_equal(reinitialise(broken, 300.0).temps_K, np.full(12, 300.0))
