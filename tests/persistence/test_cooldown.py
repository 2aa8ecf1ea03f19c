"""The exact cool-down against the model's own time stepping with the engine off."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from vtms_ecu.model.network import Inputs, State
from vtms_ecu.model.params import ENGINE_OUTLET, NODES

from .conftest import AMBIENT_K

ENGINE_OFF = Inputs(0.0, 0.0, 0.0, AMBIENT_K, False)


def _stepped(model, state, elapsed_s, dt_s):
    for _ in range(round(elapsed_s / dt_s)):
        state, _ = model.step(state, ENGINE_OFF, dt_s)
    return state


@pytest.mark.parametrize("elapsed_s", [1800.0, 7200.0, 43200.0])
def test_matches_model_step_with_engine_off(model, cooldown, hot_state, elapsed_s):
    # dt 1 s: small against the fastest cool-down mode (~10 s), so Model.step is the
    # reference here; 12 h are 43200 steps (about a second).
    stepped = _stepped(model, hot_state, elapsed_s, dt_s=1.0)
    exact = cooldown.propagate(hot_state, elapsed_s, AMBIENT_K)
    # The bar is 0.5 K; the two are the same linear network, so they agree to the
    # stepping error (second order, ~1e-6 K), which the tighter bound proves.
    err = np.abs(exact.temps_K - stepped.temps_K)
    assert err.max() < 0.5
    assert err.max() < 1e-3, dict(zip(NODES, err.round(6), strict=True))
    # The pellet is stepped with the outlet at the start of each step (first order in dt).
    assert abs(exact.pellet_K - stepped.pellet_K) < 0.05
    assert exact.opening == pytest.approx(stepped.opening, abs=1e-3)
    assert exact.fan_on == stepped.fan_on


def test_zero_elapsed_is_identity(cooldown, hot_state):
    assert cooldown.propagate(hot_state, 0.0, AMBIENT_K) is hot_state


def test_composition(cooldown, hot_state):
    once = cooldown.propagate(hot_state, 5400.0, AMBIENT_K)
    twice = cooldown.propagate(cooldown.propagate(hot_state, 1800.0, AMBIENT_K), 3600.0, AMBIENT_K)
    # Exact solution: the semigroup property holds to round-off.
    assert np.allclose(once.temps_K, twice.temps_K, atol=1e-9)
    assert once.pellet_K == pytest.approx(twice.pellet_K, abs=1e-6)


def test_relaxes_to_ambient_monotonically_in_energy(model, cooldown, hot_state):
    times = [0.0, 600.0, 3600.0, 6 * 3600.0, 3 * 86400.0]
    energies = [
        model.stored_energy_J(cooldown.propagate(hot_state, t, AMBIENT_K), AMBIENT_K) for t in times
    ]
    assert all(a > b for a, b in itertools.pairwise(energies))
    month = cooldown.propagate(hot_state, 30 * 86400.0, AMBIENT_K)
    assert np.allclose(month.temps_K, AMBIENT_K, atol=1e-6)
    assert month.opening == 0.0 and not month.fan_on


def test_time_constants(cooldown):
    taus = cooldown.time_constants_s
    assert len(taus) == len(NODES)
    assert all(t > 0 for t in taus) and list(taus) == sorted(taus, reverse=True)
    # The engine loses its heat over hours, not seconds nor days (thesis: cool-down of
    # the order of 1-2 h time constant for the block).
    assert 1800.0 < taus[0] < 6 * 3600.0


def test_propagate_rejects_bad_arguments(cooldown, hot_state):
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            cooldown.propagate(hot_state, bad, AMBIENT_K)


@pytest.mark.parametrize("coolant_degC", [-20.0, 10.0, 45.0, 85.0])
def test_soak_profile_bounded_by_the_measurements(cooldown, coolant_degC):
    coolant = 273.15 + coolant_degC
    s = cooldown.soak_profile(coolant, AMBIENT_K)
    lo, hi = min(coolant, AMBIENT_K), max(coolant, AMBIENT_K)
    assert np.all(s.temps_K >= lo - 1e-9) and np.all(s.temps_K <= hi + 1e-9)
    assert s.temps_K[ENGINE_OUTLET] == coolant and s.pellet_K == coolant


def test_soak_profile_of_a_soaked_engine_is_uniform(cooldown):
    s = cooldown.soak_profile(AMBIENT_K, AMBIENT_K)
    assert np.array_equal(s.temps_K, State.uniform(AMBIENT_K).temps_K)


def test_temps_at_agrees_with_propagate(cooldown, hot_state):
    times = np.array([0.0, 60.0, 3600.0])
    curve = cooldown.temps_at(hot_state, times, AMBIENT_K)
    for row, t in zip(curve, times, strict=True):
        assert np.allclose(row, cooldown.propagate(hot_state, float(t), AMBIENT_K).temps_K)
