"""The sensor model: analytic lag, noise statistics, quantisation, faults."""

from __future__ import annotations

import numpy as np
import pytest

from vtms_ecu.sim.sensors import SensorFault, SensorModel, first_order_lag, quantise


@pytest.mark.parametrize("uniform", [True, False])
def test_ramp_response_is_exact(uniform):
    rng = np.random.default_rng(3)
    t = np.arange(0.0, 30.0, 0.5) if uniform else np.sort(np.r_[0.0, rng.uniform(0, 30, 80)])
    tau, slope = 1.5, 2.0
    y = first_order_lag(t, 5.0 + slope * t, tau)
    exact = 5.0 + slope * (t - tau * (1 - np.exp(-t / tau)))
    # Exact for piecewise-linear input: only round-off.
    np.testing.assert_allclose(y, exact, atol=1e-10)


def test_step_response_approaches_the_analytic_exponential():
    h, tau = 1e-3, 2.0
    t = np.arange(0.0, 10.0, h)
    u = (t >= 1.0).astype(float)
    y = first_order_lag(t, u, tau)
    exact = np.where(t >= 1.0, 1 - np.exp(-(t - 1.0) / tau), 0.0)
    # The sampled step is a ramp over one sample: the error is at most h / tau.
    assert np.max(np.abs(y - exact)) <= h / tau
    assert y[np.searchsorted(t, 1.0 + tau)] == pytest.approx(1 - np.exp(-1), abs=h / tau)


def test_noise_statistics_and_quantisation():
    n = 200_000
    t = np.arange(n) * 0.1
    s = SensorModel(time_constant_s=0.0, noise_K=0.3, quantum_K=0.1)
    true = np.full(n, 350.0)
    y = s.measure(t, true, np.random.default_rng(0))
    err = y - true
    # Quantising N(0, 0.3) at 0.1 adds q^2/12 of variance: sqrt(0.09 + 0.000833) = 0.3014.
    assert np.std(err) == pytest.approx(np.sqrt(0.09 + 0.1**2 / 12), rel=0.01)  # 1 %: n = 2e5
    assert abs(np.mean(err)) < 4 * 0.3 / np.sqrt(n)
    grid = (y - 273.15) / 0.1
    np.testing.assert_allclose(grid, np.round(grid), atol=1e-6)  # on the 0.1 degC grid


def test_quantisation_error_is_within_half_a_step():
    y = np.linspace(300.0, 301.0, 1001)
    q = quantise(y, 0.1, 273.15)
    assert np.max(np.abs(q - y)) <= 0.05 + 1e-9


def test_faults():
    t = np.arange(0.0, 100.0)
    true = 300.0 + t
    faults = (
        SensorFault("gap", 10, 20),
        SensorFault("stuck", 30, 40),
        SensorFault("open_circuit", 50, 60, 1645.15),
        SensorFault("jump", 70, 100, 15.0),
    )
    y = SensorModel(0.0, 0.0, 0.0, faults).measure(t, true, np.random.default_rng(0))
    assert np.isnan(y[10:20]).all() and np.isfinite(y[:10]).all()
    assert (y[30:40] == true[30]).all() and y[40] == true[40]
    assert (y[50:60] == 1645.15).all()
    np.testing.assert_allclose(y[70:], true[70:] + 15.0)
    with pytest.raises(ValueError, match="choose from"):
        SensorFault("melted", 0, 1)


def test_seeded_generator_reproduces_the_readings():
    t = np.arange(0.0, 50.0)
    s = SensorModel(1.5, 0.3, 0.1)
    a = s.measure(t, 300 + t, np.random.default_rng(7))
    b = s.measure(t, 300 + t, np.random.default_rng(7))
    c = s.measure(t, 300 + t, np.random.default_rng(8))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
