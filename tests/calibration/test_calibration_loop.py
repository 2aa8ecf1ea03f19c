"""The fit and the effect loop against data with a known truth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vtms_ecu.calibration import fit as ft
from vtms_ecu.calibration import loop, plant
from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration.data import Recording
from vtms_ecu.calibration.loop import run_loop
from vtms_ecu.calibration.matrix import plant_setup
from vtms_ecu.model.effects import EFFECTS
from vtms_ecu.vehicle import load_vehicle

TRUE = {"heat_input_scale": 1.15, "radiator_ua": 0.75}
CH = "coolant_engine_out_degC"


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


def test_a_joint_pass_is_restarted_while_it_pays(vehicle):
    # Passes cut short (two iterations each) stand in for a pass that stopped on a ripple of
    # the cost: each restart goes on from where the last stopped, until one gains < 2 %.
    setup = dataclasses.replace(plant_setup(vehicle), dt_s=2.0)
    recs = [_model_recording(vehicle, setup, TRUE, "wltc+cruise600", 20.0, 3)]
    start = cp.defaults()
    one = ft.fit(setup, recs, "all", [p.name for p in cp.PARAMETERS], start, max_nfev=2)
    joint = ft.joint_fit(setup, recs, start, max_nfev=2)
    assert joint.rmse_K < (1 - ft.RESTART_GAIN) * one.rmse_K
    for name, truth in TRUE.items():
        assert abs(joint.values[name] - truth) < abs(one.values[name] - truth)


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
    cal, val = plant.plant_datasets(vehicle, [], 0, CAL, VAL)
    lr = run_loop(setup, cal, val, max_rounds=1)
    return lr, _val_rmse(vehicle, lr.baseline, val), _val_rmse(vehicle, lr.final, val), val


@pytest.mark.slow
def test_no_effect_in_the_plant_adds_none(vehicle, no_effect):
    lr, _, _, val = no_effect
    assert lr.added == []
    setup, zs = plant_setup(vehicle, DT_S), loop.draws()
    # A round's refit replaces the model only where it scores better on validation.
    score = [loop.validation_score(setup, c, val, CH, zs) for c in (lr.baseline, lr.final)]
    assert score[1] <= score[0] + 1e-9


@pytest.fixture(scope="module")
def sensor_lag(vehicle):
    setup = plant_setup(vehicle, DT_S)
    cal, val = plant.plant_datasets(vehicle, [plant.PLANT_EFFECTS["sensor_lag"]], 0, CAL, VAL)
    return cal, val, run_loop(setup, cal, val, max_rounds=1)


def _val_rmse(vehicle, cand, val):
    setup = plant_setup(vehicle, DT_S)
    return ft.metrics(ft.predict_all(setup, cand, val), [CH])[CH]["rmse_K"]


def _model_data(vehicle, effect, route, ambient_degC, seed):
    """The model itself (file defaults + `effect`, dt 2 s) on a plant route's inputs, with
    the sensor's 0.05 K noise: data whose only difference from the file is that effect."""
    setup = dataclasses.replace(plant_setup(vehicle), dt_s=2.0)
    rec = plant.run_plant(vehicle, route, ambient_degC, (), seed).recording
    clean = ft.predict(setup, ft.Candidate(cp.defaults(), (effect,)), rec).model_K[CH]
    noisy = clean + np.random.default_rng(seed).normal(0.0, 0.05, len(clean))
    return setup, Recording(rec.name, rec.trace, {CH: noisy}, rec.signals)


@pytest.mark.slow
def test_sensor_lag_in_the_plant_is_named_first_and_fixes_the_residual(
    vehicle, no_effect, sensor_lag
):
    _, val, lr = sensor_lag
    base, final = _val_rmse(vehicle, lr.baseline, val), _val_rmse(vehicle, lr.final, val)
    reference = no_effect[2]
    tau = lr.added[0].values[0] if lr.added else None
    print(f"sensor lag: validation {base:.3f} -> {final:.3f} K (no-effect {reference:.3f} K),"
          f" fitted time constant {tau} s (plant 25 s + its own sensor and hose)")  # fmt: skip
    assert lr.added and lr.added[0].name == "sensor_lag"
    # Issue 7: half the residual, or within 0.3 K of the same calibration without the effect;
    # asked here with a margin of 0.3 K on the second.
    assert final <= 0.5 * base or final <= reference
    # The plant's lag is 25 s (its hose and 1 s sensor come on top); the warm-up's heat
    # transfer trades against part of it. Far from the library's 5 s start either way.
    assert tau is not None and 12.0 <= tau <= 40.0
    # The gain is the lag's own: its fitted base values with the lag switched off validate
    # worse by more than the minimum gain (the loop's own-gain test), and the tested row says so.
    setup, zs = plant_setup(vehicle, DT_S), loop.draws()
    row = next(r for r in lr.tested if r["accepted"])
    cand = ft.Candidate(lr.final.values, lr.final.effects[:1])
    on = loop.validation_score(setup, cand, val, CH, zs)
    off = loop.validation_score(setup, loop.switched_off(cand), val, CH, zs)
    assert loop.switched_off(cand).effects == ()
    assert row["validation_score_K"] <= (1 - loop.MIN_GAIN) * row["ablated_score_K"]
    assert on <= (1 - loop.MIN_GAIN) * off


@pytest.mark.slow
def test_the_verdict_does_not_move_with_noise_far_below_the_sensors(vehicle, sensor_lag):
    # Data perturbed by 0.005 K rms, a tenth of the sensor's noise: before the refits were
    # robust, 2e-11 K of round-off flipped this verdict.
    cal, val, lr = sensor_lag
    rng = np.random.default_rng(7)

    def perturbed(rec):
        meas = {k: x + rng.normal(0.0, 0.005, x.shape) for k, x in rec.measured_K.items()}
        return Recording(rec.name, rec.trace, meas, rec.signals)

    setup = plant_setup(vehicle, DT_S)
    again = run_loop(setup, [perturbed(r) for r in cal], [perturbed(r) for r in val], max_rounds=1)
    assert [e.name for e in again.added] == [e.name for e in lr.added] == ["sensor_lag"]
    # The fitted size within 10 %: the warm-up's residual, which sizes the lag, is smooth.
    assert again.added[0].values[0] == pytest.approx(lr.added[0].values[0], rel=0.1)


def test_a_hot_phase_effect_is_sized_from_the_grid_not_left_at_its_start(vehicle):
    # A wider thermostat hysteresis acts only once the thermostat works, and the hot phase's
    # cost is rough at the scale of the library's 0.5 K start (see loop.refit): a local refit
    # from there does not move. The profile over a coarse grid of sizes starts it near the
    # truth. Data from the model itself with the effect at 4 K: the grid's sizes around it
    # are 2.5 and 5 K.
    cls = EFFECTS["thermostat_hysteresis"]
    setup, data = _model_data(vehicle, cls((4.0,)), "nedc+wltc", 15.0, 3)
    start = ft.Candidate(cp.defaults())
    got = loop.profile_start(setup, [data], start, (cls.start(),))
    assert [e.name for e in got.effects] == ["thermostat_hysteresis"]
    assert 2.5 <= got.effects[0].values[0] <= 5.0
    assert got.values == start.values  # the size is chosen; the base values stay for refit


def test_the_validation_probe_points_at_the_effect_in_the_validation_data(vehicle):
    # The probe runs each candidate at each grid size on the validation data, nothing
    # refitted. Data from the model itself with hot air recirculating at 15 K (a grid size:
    # a quarter of its 0-60 K range) on a hot stop-start route: that candidate at that size
    # reproduces the data to the sensor noise; every other effect leaves the residual.
    cls = EFFECTS["air_recirculation"]
    setup, data = _model_data(vehicle, cls((15.0,)), "wltc+stopstart", 25.0, 5)
    start = ft.Candidate(cp.defaults())
    without = loop._val_rmse(setup, start, [data], CH)
    probed = loop.validation_probe(setup, start, list(EFFECTS), [data], CH)
    print({k: round(v, 3) for k, v in probed.items()}, f"without: {without:.3f} K")
    assert without > 0.5  # the effect matters on this route
    assert min(probed, key=lambda n: probed[n]) == "air_recirculation"
    # Sensor noise 0.05 K; the grid size is the truth, so only the noise is left.
    assert probed["air_recirculation"] <= 0.1
    # The runner-up stays well off (0.48 K measured): four times the noise, as a margin.
    assert sorted(probed.values())[1] > 0.2


def test_the_refit_moves_the_base_parameters_together_with_a_new_effect(vehicle):
    # Data from the model itself (the file's values) with EGR heat of 3 % of the fuel power
    # at part load. The staged calibration without the effect spreads that heat over several
    # base parameters (heat input 1.08 here). The refit's stages alone keep the profile's
    # grid size (1.875 %) and leave the calibration at 0.109 K; its last joint pass (see
    # loop.refit) moves the base parameters together with the share.
    effect = EFFECTS["egr_cooler"]((0.03,))
    setup, data = _model_data(vehicle, effect, "nedc+wltc", 15.0, 5)
    values, _ = ft.calibrate_staged(setup, [data], starts=1, max_nfev=10)
    bent = ft.Candidate(values)
    plan = ft.make_plan(setup, [data], "all")
    got = loop.refit(setup, [data], bent, (EFFECTS["egr_cooler"].start(),), 10)
    before, after = loop.cal_rmse(setup, plan, bent), loop.cal_rmse(setup, plan, got)
    share = got.effects[0].values[0]
    print(f"egr refit: calibration {before:.3f} -> {after:.3f} K, share {share:.4f}, heat input"
          f" {values['heat_input_scale']:.3f} -> {got.values['heat_input_scale']:.3f}")  # fmt: skip
    # Half: the stages alone end at 0.56 of the start (0.109 against 0.196 K), the joint
    # pass at 0.38, near the 0.05 K noise.
    assert after < 0.5 * before
    # Off the profile's grid, towards the truth; the htc and air-path multipliers the
    # effect trades against keep some of it.
    assert 0.02 <= share <= 0.04
    assert abs(got.values["heat_input_scale"] - 1.0) < 0.5 * abs(values["heat_input_scale"] - 1.0)
