"""The maths of the published sigma: the error covariance with its consider part, the observer
with the vehicle file's parameter uncertainty, and the structure term."""

from __future__ import annotations

import copy
import dataclasses
import math
import sys

import numpy as np
import pytest

from vtms_ecu.errors import ConfigError
from vtms_ecu.model.covariance import ErrorCovariance, prior_factor
from vtms_ecu.model.network import Inputs, Model, State
from vtms_ecu.model.observer import Observer
from vtms_ecu.model.output_sigma import RATE_TIME_S, OutputSigma
from vtms_ecu.model.params import ENGINE_OUTLET, HEAD_JACKET, OIL, VALVE_BRIDGE
from vtms_ecu.model.uncertainty import OUTPUTS, StructureError
from vtms_ecu.vehicle import load_vehicle, reference_vehicle_path, vehicle_from_mapping

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

RPM = 2 * math.pi / 60
DT = 0.1


def _scalar(q_rate: float, r_params: int = 1) -> ErrorCovariance:
    return ErrorCovariance(np.array([q_rate]), r_params, max_std_K=1e6, n_capped=1)


def test_scalar_filter_reaches_the_riccati_steady_state_and_its_consider_part():
    # x' = a x + g p + w, z = x + v: the steady prior p- solves p- = a^2 p- r / (p- + r) + q;
    # the consider part W = (1 - k)(a W + g sigma_p) settles at (1-k) g sigma_p / (1 - (1-k) a).
    a, q, r, g, sigma_p = 0.95, 0.04, 0.25, 0.3, 0.5
    cov = _scalar(q / DT)
    cov.reset(np.array([9.0]))
    f, gl = np.array([[a]]), np.array([[g * sigma_p]])
    for _ in range(400):
        cov.predict(f, DT, gl)
        cov.update(0, float(cov.p[0, 0]) + r)
    # Riccati: p-^2 + p- (r (1 - a^2) - q) - q r = 0
    b = r * (1 - a * a) - q
    prior = (-b + math.sqrt(b * b + 4 * q * r)) / 2
    posterior = prior * r / (prior + r)
    k = prior / (prior + r)
    w = (1 - k) * g * sigma_p / (1 - (1 - k) * a)
    assert cov.p[0, 0] == pytest.approx(posterior, rel=1e-9)  # converged to round-off
    assert cov.w[0, 0] == pytest.approx(w, rel=1e-9)
    assert cov.variance([0])[0] == pytest.approx(posterior + w * w, rel=1e-9)
    assert cov.noise_variance([0])[0] == pytest.approx(posterior, rel=1e-9)


def test_scalar_open_loop_variance_is_the_closed_form_sum():
    a, q, g, sigma_p, p0, n = 0.98, 0.01, 0.2, 0.3, 4.0, 250
    cov = _scalar(q / DT)
    cov.reset(np.array([p0]))
    grown = []
    for _ in range(n):
        cov.predict(np.array([[a]]), DT, np.array([[g * sigma_p]]))
        grown.append(float(cov.variance([0])[0]))
    noise = a ** (2 * n) * p0 + q * (1 - a ** (2 * n)) / (1 - a * a)
    consider = (g * sigma_p * (1 - a**n) / (1 - a)) ** 2
    assert grown[-1] == pytest.approx(noise + consider, rel=1e-9)
    assert cov.w[0, 0] == pytest.approx(g * sigma_p * (1 - a**n) / (1 - a), rel=1e-9)


def test_prior_factor_reproduces_a_correlated_singular_covariance():
    s = np.array([0.15, 0.3, 0.0, 2.0])
    corr = np.array(
        [[1.0, -0.6, 0.0, 0.2], [-0.6, 1.0, 0.0, 0.1], [0.0, 0.0, 1.0, 0.0], [0.2, 0.1, 0.0, 1.0]]
    )
    cov = corr * np.outer(s, s)
    factor = prior_factor(cov)
    assert factor.shape == (4, 3)  # the parameter with no uncertainty adds no column
    np.testing.assert_allclose(factor @ factor.T, cov, atol=1e-12)


# --- the observer with the vehicle file's parameters --------------------------------------


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle()


def _run(vehicle, uncertainty, measured_s: tuple[float, float], seconds: float = 600.0):
    """A warm-up at 2000 rpm, 8 bar; the sensor (the model itself, offset 1 K) is used inside
    ``measured_s`` only. Returns the states and the total variance of the four outputs."""
    model = Model(vehicle.thermal)
    observer = Observer(model, uncertainty=uncertainty)
    state = State.uniform(293.15)
    u = Inputs(2000 * RPM, 8e5, 50 / 3.6, 293.15, True)
    nodes = [HEAD_JACKET, VALVE_BRIDGE, ENGINE_OUTLET, OIL]
    states, variances = [], []
    for k in range(round(seconds / DT)):
        t = k * DT
        measured = None
        if measured_s[0] <= t < measured_s[1]:
            measured = float(state.temps_K[ENGINE_OUTLET]) + 1.0
        state = observer.step(state, u, DT, measured).state
        states.append(state.temps_K.copy())
        variances.append(observer.variance(nodes))
    return np.array(states), np.array(variances), observer


def test_consider_parameters_leave_the_estimate_unchanged_and_widen_the_band(vehicle):
    without, var_without, plain = _run(vehicle, None, (0.0, 600.0))
    with_, var_with, considering = _run(vehicle, vehicle.uncertainty, (0.0, 600.0))
    assert not plain.considers_parameters and considering.considers_parameters
    np.testing.assert_array_equal(with_, without)  # the gain is the filter's own: bit for bit
    np.testing.assert_array_equal(considering.std_K, plain.std_K)  # its own P is the same too
    assert np.all(var_with >= var_without - 1e-12)
    # Warm, the metal leads the coolant by what the heat transfer says: the parameters' doubt
    # about it is far above the filter's own (1 K here is well clear of round-off).
    assert var_with[-1, 1] ** 0.5 > var_without[-1, 1] ** 0.5 + 1.0


def test_sigma_grows_open_loop_and_shrinks_with_measurements(vehicle):
    _, var, _ = _run(vehicle, vehicle.uncertainty, (0.0, 200.0), seconds=400.0)
    sigma = np.sqrt(var)
    closed, opened = round(199.0 / DT), round(399.0 / DT)
    coolant = sigma[:, 2]
    # Open loop from 200 s: the engine-out coolant's sigma grows (nothing corrects it; in the
    # first steps its neighbours' anti-correlated errors may still mix in) and ends far above
    # the filter's sensor-held value.
    samples = coolant[[round(t / DT) for t in (210.0, 250.0, 300.0, 350.0, 399.0)]]
    assert np.all(np.diff(samples) > 0)
    assert coolant[opened] > 3 * coolant[closed]
    # With the sensor again (a fresh run, measured from 300 s): it comes back down.
    _, var2, _ = _run(vehicle, vehicle.uncertainty, (300.0, 400.0), seconds=400.0)
    sigma2 = np.sqrt(var2)
    before = round(299.0 / DT)
    assert sigma2[-1, 2] < 0.1 * sigma2[before, 2]
    assert sigma2[-1, 0] < 0.1 * sigma2[before, 0]  # the head-jacket coolant it mixes with too
    # (The metal need not: the filter's heat-bias state takes the coolant's error for wall heat,
    # which it is only in part; the consider part says how much that costs the valve bridge.)


def test_reset_keeps_a_larger_start_std_and_forgets_the_parameters_part(vehicle):
    observer = Observer(Model(vehicle.thermal), uncertainty=vehicle.uncertainty)
    start = np.full(12, 1.0)
    start[VALVE_BRIDGE] = 50.0
    observer.reset(std_K=start)
    std = np.sqrt(observer.variance([VALVE_BRIDGE, ENGINE_OUTLET]))
    assert std[0] == pytest.approx(50.0)
    assert std[1] == pytest.approx(observer.params.initial_std_K)  # the default is larger


# --- the structure term and the vehicle file -------------------------------------------------


def test_structure_term_is_the_stated_formula():
    u = load_vehicle().uncertainty
    structure = (
        StructureError("stagnant_coolant", 0.5, 0.1, "s", "valve_bridge", 0.0),
        StructureError("valve_bridge", 2.0, 0.2, "s", "", 10.0),
        StructureError("coolant_engine_out_model", 1.0, 0.0, "s", "", 0.0),
        StructureError("oil", 0.0, 0.5, "s", "", 0.0),
    )
    out = OutputSigma(dataclasses.replace(u, structure=structure))
    temps = np.full(12, 350.0)
    temps[VALVE_BRIDGE] = 450.0
    temps[OIL] = 356.0
    # A first state: no rate yet; the valve bridge leads by 100 K, the oil by 6 K.
    np.testing.assert_allclose(
        out.structure_K(temps), [math.hypot(0.5, 10.0), math.hypot(2.0, 20.0), 1.0, 3.0]
    )
    observer = Observer(Model(load_vehicle().thermal))
    out.sigmas_K(observer, temps, 0.0)
    hotter = temps.copy()
    hotter[VALVE_BRIDGE] += 1.0  # 10 K/s over one 0.1 s step: the mean rate moves by dt / 10 s
    out.sigmas_K(observer, hotter, DT)
    rate = 10.0 * DT / RATE_TIME_S
    assert out.rate_K_per_s[1] == pytest.approx(rate)
    assert out.structure_K(hotter)[1] == pytest.approx(
        math.sqrt(2.0**2 + (0.2 * 101.0) ** 2 + (10.0 * rate) ** 2)
    )


@pytest.fixture(scope="module")
def reference_mapping() -> dict:
    return tomllib.loads(reference_vehicle_path().read_text(encoding="utf-8"))


def test_reference_vehicle_states_a_sourced_structure_error_for_every_output(reference_mapping):
    u = vehicle_from_mapping(reference_mapping).uncertainty
    stated = reference_mapping["uncertainty"]["structure"]
    assert tuple(s.output for s in u.structure) == OUTPUTS
    for s in u.structure:
        assert s.std_K == stated[s.output]["std_K"]
        assert s.source == stated[s.output]["source"]
        assert s.lead_output in OUTPUTS


@pytest.mark.parametrize(
    ("entry", "message"),
    [
        ({"std_K": 1.0}, "structure.oil.source: missing"),
        ({"std_K": -1.0, "source": "x"}, "structure.oil.std_K"),
        ({"std_K": 1.0, "source": "x", "lead_of": "exhaust"}, "structure.oil.lead_of"),
        ({"std_K": 1.0, "source": "x", "lag": 3.0}, "structure.oil.lag"),
    ],
)
def test_a_wrong_structure_entry_names_its_key(reference_mapping, entry, message):
    data = copy.deepcopy(reference_mapping)
    data["uncertainty"]["structure"]["oil"] = entry
    with pytest.raises(ConfigError, match=message.replace(".", r"\.")):
        vehicle_from_mapping(data)


def test_a_file_without_a_structure_section_keeps_working(reference_mapping):
    data = copy.deepcopy(reference_mapping)
    del data["uncertainty"]["structure"]
    u = vehicle_from_mapping(data).uncertainty
    assert all(s.source.startswith("default") for s in u.structure)
    assert {s.output for s in u.structure} == set(OUTPUTS)


def test_a_model_held_off_its_sensor_by_the_gate_gets_the_sigma_of_that_gap():
    # A warm start trusted to 1 K while the sensor reads 6 K off, the engine stopped: the
    # innovation (6 K) is beyond the gate (5 sigma of ~1.1 K), so no correction comes; the gap
    # must still show in the sigma, through the innovation term, not leave it at ~1 K.
    vehicle = load_vehicle()
    model = Model(vehicle.thermal)
    obs = Observer(model, uncertainty=vehicle.uncertainty)
    state = State.uniform(330.0)
    obs.reset(std_K=np.full(len(state.temps_K), 1.0), exact=True)
    out = OutputSigma(vehicle.uncertainty)
    before = out.sigmas_K(obs, state.temps_K, 0.0)[2]
    off = Inputs(0.0, 0.0, 0.0, 293.15, False)
    for _ in range(round(60.0 / DT)):
        step = obs.step(state, off, DT, float(state.temps_K[ENGINE_OUTLET]) + 6.0)
        assert not step.corrected  # gated: the covariance says 1 K, the sensor says 6
        state = step.state
        sigma = out.sigmas_K(obs, state.temps_K, DT)
    i = OUTPUTS.index("coolant_engine_out_model")
    # after 2 of the innovation's 30 s time constants, rms ~ 0.86 x 6 K, times its fraction
    fraction = next(
        t.innovation_fraction for t in vehicle.uncertainty.structure if t.output == OUTPUTS[i]
    )
    assert sigma[i] > 0.8 * 6.0 * fraction > before
