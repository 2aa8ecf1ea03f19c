"""The fit and the effect loop against data with a known truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vtms_ecu.calibration import fit as ft
from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration import plant
from vtms_ecu.calibration.data import Recording
from vtms_ecu.calibration.matrix import loop_on_plant, plant_setup
from vtms_ecu.vehicle import load_vehicle

TRUE = {"heat_input_scale": 1.15, "radiator_ua": 0.75}


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle()


def _model_recording(vehicle, setup, values, route, ambient, seed):
    """Data from the model itself (plus white noise): the fit's own structure, known truth."""
    rec = plant.run_plant(vehicle, route, ambient, (), seed).recording
    pred = ft.predict(setup, ft.Candidate({**cp.defaults(), **values}), rec)
    clean = pred.model_K["coolant_engine_out_degC"]
    noisy = clean + np.random.default_rng(seed).normal(0.0, 0.05, len(clean))
    return Recording(rec.name, rec.trace, {"coolant_engine_out_degC": noisy}, rec.signals)


def test_fit_recovers_known_parameters_with_honest_uncertainties(vehicle):
    setup = dataclasses.replace(plant_setup(vehicle), dt_s=2.0)
    recs = [_model_recording(vehicle, setup, TRUE, "wltc+cruise600", 20.0, 3)]
    r = ft.fit(setup, recs, "all", list(TRUE), cp.defaults(), max_nfev=30)
    for name, truth in TRUE.items():
        # 1 %: the weak prior towards the file's values pulls by a few tenths of a percent
        # (the noise alone would allow a few times the 1-sigma below).
        assert r.values[name] == pytest.approx(truth, rel=0.01)
        assert 0.0 < r.uncertainty[name] < 0.01
    assert r.rmse_K < 0.1  # the noise is 0.05 K; the grid interpolation adds little
    assert -1.0 <= r.correlation["heat_input_scale"]["radiator_ua"] <= 1.0


# Shorter routes than the full matrix (`vtms-ecu bench calibration` with VTMS_BENCH_MATRIX=1)
# to keep CI short: a cold NEDC into a WLTC to calibrate, a warm WLTC into stop-start to validate.
CAL = (("nedc+wltc", 15.0),)
VAL = (("wltc+stopstart", 25.0),)


# The model at 1 s: at 2 s its own time-step error (about 1 K against the plant's 0.5 s on these
# routes) would hide effects of a few K.
DT_S = 1.0


@pytest.fixture(scope="module")
def no_effect(vehicle):
    setup = plant_setup(vehicle, DT_S)
    return loop_on_plant(vehicle, (), setup, cal_routes=CAL, val_routes=VAL, max_rounds=1)


@pytest.mark.slow
def test_no_effect_in_the_plant_adds_none(no_effect):
    lr, base, final = no_effect
    assert lr.added == []
    assert final <= base + 1e-9  # a round's refit may only help


@pytest.mark.slow
@pytest.mark.xfail(
    strict=False,
    reason="known weakness of the effect loop (issue 7): on these short routes the sensor_lag "
    "refit stays at its 5 s start and validates short of significance; the verdict flips on "
    "2e-11 K of model round-off, so the candidate refits are not yet robust",
)
def test_sensor_lag_in_the_plant_is_named_first_and_fixes_the_residual(vehicle, no_effect):
    setup = plant_setup(vehicle, DT_S)
    lr, base, final = loop_on_plant(vehicle, ("sensor_lag",), setup, cal_routes=CAL,
                                    val_routes=VAL, max_rounds=2)  # fmt: skip
    assert lr.added and lr.added[0].name == "sensor_lag"
    reference = no_effect[2]
    # Issue 7: half the residual, or within 0.3 K of the same calibration without the effect.
    assert final <= 0.5 * base or final <= reference + 0.3
