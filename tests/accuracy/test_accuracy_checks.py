"""Reference-channel checks and the scoring rules on small, known signals."""

from __future__ import annotations

import numpy as np
import pytest

from vtms_ecu.accuracy import at_ticks, check_reference, lag_s, phases, score
from vtms_ecu.accuracy.checks import Context


def _ctx(n=300, bmep=None):
    t = np.arange(float(n))
    b = np.full(n, 5.0) if bmep is None else bmep
    return Context(t, np.full(n, 2000.0), b, np.ones(n), None)


def _live(n=300, seed=0):
    rng = np.random.default_rng(seed)
    return 150.0 + np.round(rng.normal(0, 0.3, n), 1)  # a live thermocouple flickers


def test_a_healthy_channel_has_no_flag():
    usable, flags = check_reference("tc", _live(), _ctx())
    assert usable.all() and flags == []


def test_jump_with_steady_operating_point_is_excluded_until_it_steps_back():
    y = _live()
    y[100:180] += 15.0
    usable, flags = check_reference("tc", y, _ctx())
    assert [f.reason for f in flags] == ["jump"]
    assert not usable[100:180].any() and usable[:100].all() and usable[180:].all()


def test_a_load_step_is_not_a_jump():
    bmep = np.where(np.arange(300) < 100, 2.0, 15.0)
    y = _live()
    y[100:] += 30.0 * (1 - np.exp(-np.arange(200) / 1.5))  # the bridge follows the load
    usable, flags = check_reference("tc", y, _ctx(bmep=bmep))
    assert usable.all() and flags == []


def test_stuck_only_while_the_engine_moves():
    y = _live()
    y[50:120] = y[50]
    bmep = np.where(np.arange(300) < 80, 2.0, 12.0)
    usable, flags = check_reference("tc", y, _ctx(bmep=bmep))
    assert [f.reason for f in flags] == ["stuck"] and flags[0].samples == 70
    assert not usable[50:120].any()
    # at a steady operating point a held value is not evidence of a fault
    _, flags = check_reference("tc", y, _ctx())
    assert flags == []


def test_open_circuit_and_gap():
    y = _live()
    y[10:20] = 1372.0  # type K burn-out reading
    y[30:35] = np.nan
    usable, flags = check_reference("tc", y, _ctx())
    assert {f.reason: f.samples for f in flags} == {"out_of_range": 10, "gap": 5}
    assert usable.sum() == 285


def test_no_interpolation_across_an_excluded_sample():
    t = np.arange(10.0)
    y = np.arange(10.0)
    usable = np.ones(10, dtype=bool)
    usable[5] = False
    ticks = np.arange(0.0, 9.0, 0.25)
    r = at_ticks(t, y, usable, ticks)
    bad = (ticks > 4) & (ticks < 6)
    assert np.isnan(r[bad]).all()
    np.testing.assert_allclose(r[~bad], ticks[~bad])


def test_lag_estimate():
    t = np.arange(0.0, 1200.0)
    rng = np.random.default_rng(1)
    lead = np.cumsum(rng.normal(0, 1, t.size))
    assert lag_s(t, np.interp(t - 20, t, lead), lead) == pytest.approx(20.0, abs=1.0)
    assert lag_s(t, lead, lead) == 0.0


def test_scores_by_phase_qualifier_and_sigma():
    n = 100
    t = np.arange(float(n))
    err = np.where(t < 50, 1.0, -3.0)
    qual = np.where(t < 90, 0, 1).astype(float)
    qual[:5] = 3  # not available: never scored
    m = phases(t, np.where(t < 80, 1.0, 0.0), np.where(t < 40, 60.0, 95.0), 88.0)
    got = score(err, np.full(n, 1.0), qual, m)
    assert got["scored_ticks"] == 95
    warm = got["phases"]["warm_up"]["all"]
    assert warm["n"] == 35 and warm["rmse_K"] == pytest.approx(1.0) and warm["within_2sigma"] == 1
    assert got["phases"]["engine_off"]["1"]["n"] == 10
    # Valid ticks beyond 3 sigma: t in 50..89 have |e| = 3 = 3 sigma (not beyond)
    assert got["valid_beyond_3sigma"] == 0.0
    no_sigma = score(err, None, qual, m)
    assert no_sigma["valid_beyond_3sigma"] is None
    assert no_sigma["phases"]["all"]["all"]["within_2sigma"] is None
    assert no_sigma["phases"]["all"]["all"]["median_band_K"] is None
    # The band's use: the median published 2 sigma over the scored ticks of a row.
    wide = score(err, np.where(t < 30, 1.0, 4.0), qual, m)
    assert wide["phases"]["all"]["all"]["median_band_K"] == 8.0  # 70 of 95 at 4 K
    assert wide["phases"]["warm_up"]["all"]["median_band_K"] == 2.0  # 25 of 35 at 1 K
