"""The step operator: the trapezoidal step it computes, and reuse that never changes a result."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vtms_ecu.model.effects import CabinHeater, EgrCooler, SurfaceConvection, with_effects
from vtms_ecu.model.linalg import StepOperator
from vtms_ecu.model.network import Inputs, Model, State
from vtms_ecu.model.params import CRANKCASE, N_NODES
from vtms_ecu.vehicle import load_vehicle

RPM = math.pi / 30.0
AMBIENT_K = 293.15
N = 4  # nodes of the small random networks


def random_operator(
    rng: np.random.Generator,
) -> tuple[StepOperator, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Random conductance and source patterns (some acting on both parts) and their data."""
    n1 = N + 1
    conductance = np.zeros((3, n1, n1))
    for k in range(3):
        a, b = rng.choice(N, 2, replace=False)
        conductance[k, a, a] = conductance[k, b, b] = 1.0
        conductance[k, a, b] = conductance[k, b, a] = -1.0
    conductance[2, 0, 0] += 0.5  # a loss to a boundary ...
    conductance[2, 0, N] = -0.7  # ... whose column part the operator must ignore here
    source = np.zeros((2, n1, n1))
    source[0, :N, N] = -rng.uniform(0.0, 1.0, N)
    source[1, 1, N] = -1.0
    capacity = rng.uniform(1.0, 3.0, N)
    scale = 1.0 / np.append(capacity, 1.0)[None, :, None]
    rows = rng.uniform(0.0, 1.0, (2, N))
    cond, src = conductance * scale, source * scale
    return StepOperator(cond, src, rows, capacity), cond, src, rows, capacity


def dense_step(cond, src, g, s, x0, h):
    """The trapezoidal step of dx/dt = -A x on the augmented system, solved directly."""
    a = np.tensordot(g, cond, 1)
    a[:, N] = 0.0  # the conductance patterns' column parts are not used
    a[:N, N] = src[:, :N, N].T @ s
    y = np.linalg.solve((2.0 / h) * np.eye(N + 1) + a, x0)
    return (4.0 / h) * y - x0, 2.0 * y


@pytest.mark.parametrize("path", ["reusable", "direct"])
def test_one_step_is_the_trapezoidal_rule_on_the_augmented_system(path: str) -> None:
    rng = np.random.default_rng(3)
    op, cond, src, rows, capacity = random_operator(rng)
    for _ in range(20):
        g = rng.uniform(0.0, 2.0, 3)
        s = rng.uniform(-5.0, 5.0, 2)
        temps = rng.uniform(250.0, 400.0, N)
        h = 0.1  # h * max A_ii stays below one: no sub-steps
        x0 = np.append(temps, 1.0)
        if path == "reusable":
            x1, integrals, e1, e0, substeps = op.step(temps.tolist(), g.tolist(), s.tolist(), h)
        else:
            x1, integrals, e1, e0, substeps = op.direct(x0, g.tolist(), s.tolist(), h)
        ref_x1, ref_int = dense_step(cond, src, g, s, x0, h)
        assert substeps == 1
        # Two ways of solving a well-conditioned 5 x 5 system: they differ by round-off.
        np.testing.assert_allclose(x1, ref_x1, rtol=1e-13)
        assert x1[N] == 1.0, "the constant of [T; 1] stays exactly one"
        np.testing.assert_allclose(integrals, rows @ ref_int[:N], rtol=1e-12)
        assert e1 == pytest.approx(capacity @ ref_x1[:N], rel=1e-13)
        assert e0 == pytest.approx(capacity @ temps, rel=1e-15)


@pytest.mark.parametrize("path", ["reusable", "direct"])
def test_a_long_step_is_split_into_sub_steps_that_compose(path: str) -> None:
    rng = np.random.default_rng(5)
    op, cond, src, _, _ = random_operator(rng)
    g, s = [5.0, 5.0, 5.0], [1.0, 2.0]
    temps = [300.0, 320.0, 340.0, 360.0]
    dt = 8.0
    if path == "reusable":
        x1, _, _, _, substeps = op.step(temps, g, s, dt)
    else:
        x1, _, _, _, substeps = op.direct(np.append(temps, 1.0), g, s, dt)
    assert substeps > 1
    x = np.append(temps, 1.0)
    for _ in range(substeps):
        x, _ = dense_step(cond, src, np.array(g), np.array(s), x, dt / substeps)
    np.testing.assert_allclose(x1, x, rtol=1e-11)  # squaring vs stepping: round-off


@pytest.fixture(scope="module")
def vehicle_params():
    return load_vehicle().thermal


def steps_of_a_drive() -> list[Inputs]:
    """Engine off, idle, a steady cruise, a ramp, engine off again at another ambient."""
    out = [Inputs(0.0, 0.0, 0.0, AMBIENT_K, False)] * 20
    out += [Inputs(800 * RPM, 1e5, 0.0, AMBIENT_K, True)] * 20
    out += [Inputs(2000 * RPM, 6e5, 50 / 3.6, AMBIENT_K, True)] * 20
    out += [Inputs((1000 + 50 * k) * RPM, 8e5, k / 3.6, AMBIENT_K, True) for k in range(20)]
    out += [Inputs(0.0, 0.0, 0.0, AMBIENT_K + 5.0, False)] * 20
    return out


@pytest.mark.parametrize("with_effect", [False, True])
def test_reusing_the_propagator_never_changes_a_result(vehicle_params, with_effect) -> None:
    params = vehicle_params
    if with_effect:
        params = with_effects(
            params, [SurfaceConvection((30.0,)), CabinHeater((200.0,)), EgrCooler((0.05,))]
        )
    model = Model(params)
    hot = State.from_temps(np.linspace(330.0, 380.0, N_NODES), 360.0, 0.3)
    state = hot
    drive = steps_of_a_drive()
    for inputs in drive:
        fresh = Model(params)  # nothing to reuse
        expected = fresh.step(state, inputs, 0.1)
        got = model.step(state, inputs, 0.1)
        # Bit for bit: the same inputs give the same floating-point values.
        assert np.array_equal(got[0].x, expected[0].x)
        assert got[0][1:] == expected[0][1:]
        assert got[1] == expected[1]
        state = got[0]
    counts = model.step_counts
    standing = sum(not u.engine_running for u in drive)
    assert counts["direct"] == len(drive) - standing, "a running pump: solved directly"
    # Engine off: built once, reused in both phases (ambient is a source: no rebuild).
    assert counts["rebuilt"] == 1 and counts["reused"] == standing - 1


def test_effects_act_through_both_parts_of_the_step(vehicle_params) -> None:
    """An effect's conductance to ambient removes exactly its trapezoidal heat, booked as
    rejected heat, and the step's energy balance still closes."""
    g_effect = 50.0  # W/K at 100 km/h
    cruise = Inputs(2000 * RPM, 6e5, 100 / 3.6, AMBIENT_K, True)
    model = Model(with_effects(vehicle_params, [SurfaceConvection((g_effect,))]))
    plain = Model(vehicle_params)
    state = ref = State.from_temps(np.full(N_NODES, 360.0), 360.0, 0.0)
    dt = 0.1
    effect_J = booked_J = unaccounted_J = 0.0
    for _ in range(100):
        new, info = model.step(state, cruise, dt)
        ref, _ = plain.step(ref, cruise, dt)
        mean_K = 0.5 * (state.temps_K[CRANKCASE] + new.temps_K[CRANKCASE])
        effect_J += g_effect * (mean_K - AMBIENT_K) * dt
        # Rejected heat beyond the radiator and the base ambient losses: the effect's.
        booked_J += info.rejected_J - (info.radiator_heat_W + info.ambient_heat_W) * dt
        unaccounted_J += info.heat_in_J - info.rejected_J - info.stored_J
        state = new
    assert effect_J > 1e4
    # Both sides are the same trapezoidal integral: equal to round-off (1e-9 of ~3e4 J).
    assert booked_J == pytest.approx(effect_J, rel=1e-9)
    # Round-off of ~1e6 J step energies over 100 steps.
    assert abs(unaccounted_J) < 1e-6 * effect_J
    assert state.temps_K[CRANKCASE] < ref.temps_K[CRANKCASE] - 0.5


def test_simulate_records_every_step_as_the_step_returns_it(vehicle_params) -> None:
    from vtms_ecu.model.network import StepInfo
    from vtms_ecu.model.simulate import FLOW_CHANNELS, Trace, simulate

    assert StepInfo._fields[: len(FLOW_CHANNELS)] == FLOW_CHANNELS
    drive = steps_of_a_drive()
    n = len(drive)
    dt = 0.1
    time_s = np.arange(n + 1) * dt
    trace = Trace(
        time_s=time_s,
        engine_speed_rad_s=np.array([u.engine_speed_rad_s for u in drive] + [0.0]),
        bmep_Pa=np.array([u.bmep_Pa for u in drive] + [0.0]),
        vehicle_speed_m_s=np.array([u.vehicle_speed_m_s for u in drive] + [0.0]),
        engine_running=np.array([u.engine_running for u in drive] + [False]),
        temp_ambient_K=np.full(n + 1, AMBIENT_K),
    )
    model = Model(vehicle_params)
    result = simulate(model, trace, dt, State.uniform(AMBIENT_K))
    state = State.uniform(AMBIENT_K)
    mid = (np.arange(n) + 0.5) * dt
    for k in range(n):
        u = Inputs(
            float(np.interp(mid[k], time_s, trace.engine_speed_rad_s)),
            float(np.interp(mid[k], time_s, trace.bmep_Pa)),
            float(np.interp(mid[k], time_s, trace.vehicle_speed_m_s)),
            AMBIENT_K,
            bool(trace.engine_running[k]),
        )
        state, info = model.step(state, u, dt)
        assert np.array_equal(result.temps_K[k + 1], state.temps_K)
        assert result.opening[k + 1] == state.opening
        assert result.pellet_K[k + 1] == state.pellet_K
        for name in FLOW_CHANNELS:
            assert result.channels[name][k + 1] == getattr(info, name)
    assert result.stored_J[-1] == pytest.approx(model.stored_energy_J(state, AMBIENT_K), rel=1e-9)
