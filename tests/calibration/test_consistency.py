"""Do the recordings agree: each recording's own warm-up heat against the calibrated model's."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from vtms_ecu.calibration import consistency as cs
from vtms_ecu.calibration import fit as ft
from vtms_ecu.calibration import plant
from vtms_ecu.calibration.matrix import plant_setup
from vtms_ecu.model.effects import EFFECTS
from vtms_ecu.vehicle import load_vehicle

CH = "coolant_engine_out_degC"


def test_correlation_samples_count_white_noise_once_and_a_slow_residual_many_times():
    rng = np.random.default_rng(3)
    white = rng.normal(size=20000)
    assert 1.0 <= cs.correlation_samples(white) < 1.1
    # AR(1) with phi 0.9: (1 + phi) / (1 - phi) = 19 samples per independent one. Summed up
    # to the first zero (about lag 40) the estimate's spread is sqrt(2 (2 * 40 + 1) / 20000)
    # ~ 9 % (Sokal), and the cut-off shortens it a little: 25 %.
    e = np.empty(20000)
    e[0] = 0.0
    for k in range(1, e.size):
        e[k] = 0.9 * e[k - 1] + white[k]
    assert cs.correlation_samples(e) == pytest.approx(19.0, rel=0.25)
    assert cs.correlation_samples(np.full(50, 2.0)) == 1.0  # nothing varies: one sample each
    assert cs.correlation_samples(np.array([1.0, np.nan])) == 1.0
    # A warm-up's residual is one smooth bump: four to five independent samples however
    # finely the grid cuts it.
    for n in (30, 100):
        bump = np.sin(np.linspace(0.0, np.pi, n))
        assert 3.0 < n / cs.correlation_samples(bump) < 6.0
    # On a short record the estimate runs low (80 samples of the AR(1) above: median 9 of
    # 19); the floor is what the caller knows of the residual's time scale.
    assert cs.correlation_samples(e[:80], floor=6.0) >= 6.0


def _row(name, scale, sigma):
    return cs.RecordingHeat(name, scale, sigma, 1.0, 2.0, 1.0, 2.0)


def test_a_recording_stands_out_only_far_from_the_median_in_both_per_cent_and_sigma():
    rows = [_row("a", 1.0, 0.02), _row("b", 1.02, 0.02), _row("c", 0.98, 0.02),
            _row("far", 0.75, 0.02), _row("vague", 1.16, 0.1),
            _row("warm", None, None)]  # fmt: skip
    out = cs.summarise(rows)
    flags = {r["recording"]: r["stands_out"] for r in out["recordings"]}
    # 'far' is 25 % and 12 sigma off; 'vague' 16 % but 1.6 sigma; the warm restart has no
    # warm-up to refit and is listed, not judged.
    assert flags == {"a": False, "b": False, "c": False, "far": True, "vague": False, "warm": None}
    assert out["disagree"] and out["judged"] == 5 and out["median"] == pytest.approx(1.0)
    # The 10 % is of the median: at a median of 0.5, 0.07 off is 14 % and stands out.
    low = cs.summarise([_row("a", 0.5, 0.005), _row("b", 0.51, 0.005), _row("c", 0.43, 0.005)])
    assert [r["stands_out"] for r in low["recordings"]] == [False, False, True]
    close = cs.summarise([_row("a", 1.0, 0.001), _row("b", 1.02, 0.001), _row("c", 1.06, 0.001)])
    assert not close["disagree"]  # 40 sigma apart, but 4 % from their median
    assert close["chi2_reduced"] > 100.0  # the scatter in sigma is a figure, not the test
    # Of two, neither can be named; they disagree when their difference passes the same test.
    pair = cs.summarise([_row("a", 1.0, 0.02), _row("b", 0.8, 0.02)])
    assert pair["disagree"] and [r["stands_out"] for r in pair["recordings"]] == [None, None]
    assert not cs.summarise([_row("a", 1.0, 0.05), _row("b", 0.85, 0.05)])["disagree"]  # 2 sigma
    alone = cs.summarise([_row("a", 1.0, 0.02), _row("warm", None, None)])
    assert alone["median"] is None and not alone["disagree"] and alone["judged"] == 1
    # A sigma that is not finite is not judged, and is not written as NaN.
    flat = cs.summarise([_row("a", 1.0, 0.02), _row("b", 1.0, 0.02), _row("nan", 0.5, math.nan)])
    assert flat["judged"] == 2 and flat["recordings"][2]["sigma"] is None
    json.dumps(flat, allow_nan=False)


@pytest.fixture(scope="module")
def five_warm_ups():
    """Five plant cold starts; on one of them the cabin heater ran, which no log says."""
    v = load_vehicle()
    heater = EFFECTS["cabin_heater"]((150.0,))
    recs = [
        plant.run_plant(v, "nedc", 5.0, (), seed=s, name=f"nedc{s}").recording for s in range(3)
    ]
    recs.append(plant.run_plant(v, "nedc", 5.0, (heater,), seed=7, name="heater").recording)
    recs.append(plant.run_plant(v, "wltc", 15.0, (), seed=8, name="wltc").recording)
    return plant_setup(v, dt_s=2.0), recs


def test_the_trip_with_an_unlogged_heater_stands_out_and_fits_with_its_own_heat(five_warm_ups):
    setup, recs = five_warm_ups
    cand = ft.Candidate(dict(plant.TRUTH))  # the plant's own parameters, the heater unknown
    out = cs.consistency(setup, cand, recs, CH)
    rows = {r["recording"]: r for r in out["recordings"]}
    assert [n for n, r in rows.items() if r["stands_out"]] == ["heater"]
    assert out["disagree"]
    # The heater (110 W/K of its 150 at 5 degC) takes some 4-6 kW at 40-60 K over ambient;
    # the warm-up asked for 0.80 of the heat in the run that set this bound (+-0.1: another
    # seed of the noise or another model step).
    assert 0.7 < rows["heater"]["scale"] < 0.9
    assert not rows["heater"]["at_bound"]
    # Once its heat is known the model follows it: the max falls to well under half.
    assert rows["heater"]["own_max_abs_K"] < 0.5 * rows["heater"]["max_abs_K"]
    # It warms up more than a minute later than the model thinks, within half a minute with
    # its own heat (one grid step of the fit is 10 s).
    assert rows["heater"]["warm_up_error_s"] < -60.0
    assert abs(rows["heater"]["own_warm_up_error_s"]) < 30.0
    for name in ("nedc0", "nedc1", "nedc2", "wltc"):
        assert abs(rows[name]["scale"] - out["median"]) < cs.MIN_DEVIATION
    # Without it the rest agree, the other cycle and ambient included.
    rest = cs.consistency(setup, cand, [r for r in recs if r.name != "heater"], CH)
    assert not rest["disagree"]
