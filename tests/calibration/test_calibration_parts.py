"""Calibration building blocks: parameter mapping, vehicle-file output, data, plant, lag."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from vtms_ecu.calibration import fit as ft
from vtms_ecu.calibration import loop, plant
from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration.data import Recording, read_recording, recording_from_frame
from vtms_ecu.calibration.matrix import plant_setup
from vtms_ecu.calibration.pipeline import hold_out
from vtms_ecu.calibration.vehicle_file import read_mapping, solid_cp, write_vehicle
from vtms_ecu.errors import ConfigError, DataError
from vtms_ecu.model.effects import EFFECTS, SensorLag, first_order_lag, parse_effects
from vtms_ecu.model.params import SOLIDS
from vtms_ecu.vehicle import load_vehicle, reference_vehicle_path

CH = "coolant_engine_out_degC"
VALUES = {
    "heat_input_scale": 1.2,
    "htc_coolant": 0.7,
    "htc_oil": 1.4,
    "mass_shift": 0.15,
    "radiator_ua": 0.8,
    "air_path": 1.3,
    "ambient_loss": 2.0,
    "thermostat_offset_K": -3.0,
}


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle()


def test_defaults_leave_the_parameters_as_the_file_says(vehicle):
    base = dataclasses.replace(vehicle.thermal, effects=())
    assert cp.apply(base, cp.defaults()) == base


def test_mass_shift_keeps_the_sum_of_the_solid_masses(vehicle):
    base = vehicle.thermal
    cps = solid_cp(read_mapping(reference_vehicle_path()))
    p = cp.apply(base, {"mass_shift": 0.2}, cps)
    mass = [c / k for c, k in zip(p.capacity_J_per_K[: len(SOLIDS)], cps, strict=True)]
    mass0 = [c / k for c, k in zip(base.capacity_J_per_K[: len(SOLIDS)], cps, strict=True)]
    assert sum(mass) == pytest.approx(sum(mass0), rel=1e-12)
    assert mass[0] == pytest.approx(1.2 * mass0[0])  # coolant-facing metal grew


def test_calibrated_vehicle_file_loads_to_the_fitted_parameters(tmp_path, vehicle):
    data = read_mapping(reference_vehicle_path())
    effects = (SensorLag((12.0,)), EFFECTS["cabin_heater"]((55.0,)))
    path = tmp_path / "v.toml"
    write_vehicle(path, data, VALUES, effects, "test")
    loaded = load_vehicle(path)
    expected = cp.apply(dataclasses.replace(vehicle.thermal, effects=()), VALUES, solid_cp(data))
    got = dataclasses.replace(loaded.thermal, effects=())
    np.testing.assert_allclose(got.capacity_J_per_K, expected.capacity_J_per_K, rtol=1e-9)
    for a, b in zip(got.convection, expected.convection, strict=True):
        assert a.ref_W_per_K == pytest.approx(b.ref_W_per_K)
        assert a.floor_W_per_K == pytest.approx(b.floor_W_per_K)
    assert got.thermostat.heating_temps_K == pytest.approx(expected.thermostat.heating_temps_K)
    assert got.radiator.ua_air_ref_W_per_K == pytest.approx(expected.radiator.ua_air_ref_W_per_K)
    assert got.heat_input.scale == pytest.approx(1.2)
    assert [e.name for e in loaded.thermal.effects] == ["sensor_lag", "cabin_heater"]
    assert loaded.thermal.effects[1].values == (55.0,)


def test_effect_tables_are_validated():
    with pytest.raises(ConfigError, match="outside"):
        parse_effects([{"name": "sensor_lag", "time_constant_s": -1.0}])
    with pytest.raises(ConfigError, match="twice"):
        parse_effects([{"name": "sensor_lag", "time_constant_s": 1.0}] * 2)


def test_every_effect_has_physics_and_bounded_parameters():
    for name, cls in EFFECTS.items():
        assert cls.name == name and cls.__doc__ and len(cls.__doc__) > 100
        assert 1 <= len(cls.parameters) <= 3
        assert cls.acts_on and cls.depends_on
        cls.start()  # the start values lie inside the bounds


def test_first_order_lag_matches_the_exact_ramp_response():
    t = np.linspace(0.0, 100.0, 201)
    u = 2.0 * t  # a ramp: the lagged sensor settles at u - slope * tau
    y = first_order_lag(t, u, 10.0)
    exact = 2.0 * (t - 10.0 * (1.0 - np.exp(-t / 10.0)))
    np.testing.assert_allclose(y, exact, atol=1e-9)


def test_generic_table_reads_into_si_and_rejects_missing_columns(tmp_path):
    n = 50
    df = pd.DataFrame({
        "time_s": np.arange(n, dtype=float),
        "engine_speed_rpm": np.full(n, 1500.0),
        "bmep_bar": np.full(n, 5.0),
        "vehicle_speed_kmh": np.full(n, 36.0),
        "ambient_temp_degC": np.full(n, 20.0),
        "coolant_engine_out_degC": np.linspace(20.0, 40.0, n),
    })  # fmt: skip
    path = tmp_path / "trip.csv"
    df.to_csv(path, index=False)
    rec = read_recording(path)
    assert rec.trace.vehicle_speed_m_s[0] == pytest.approx(10.0)
    assert rec.trace.bmep_Pa[0] == pytest.approx(5e5)
    assert rec.measured_K["coolant_engine_out_degC"][0] == pytest.approx(293.15)
    with pytest.raises(DataError, match="bmep_bar"):
        recording_from_frame(df.drop(columns="bmep_bar"), "x")
    cal, val = hold_out([rec], 0.3)
    assert cal[0].duration_s == pytest.approx(0.7 * rec.duration_s, abs=1.0)
    assert val[0].trace.time_s[0] >= cal[0].trace.time_s[-1]


def test_plant_sensor_is_noisy_quantised_and_late(vehicle):
    run = plant.run_plant(vehicle, "nedc", 20.0)
    m = run.recording.measured_K["coolant_engine_out_degC"] - 273.15
    # Quantised to 0.1 K (to round-off of the float conversion).
    np.testing.assert_allclose(m * 10.0, np.round(m * 10.0), atol=1e-6)
    err = m - (run.true_K - 273.15)
    # Warming up, the hose, the sensor lag and the latency keep the reading below the truth.
    warming = np.gradient(run.true_K) > 0.02
    assert np.mean(err[warming]) < -0.1


def test_can_log_decodes_into_the_same_recording(tmp_path, vehicle):
    from vtms_ecu.canio.dbc import load_database
    from vtms_ecu.recordings import table_frames, write_log

    rec = plant.run_plant(vehicle, "constant:30:120", 20.0).recording
    df = pd.DataFrame(rec.signals)
    path = tmp_path / "trip.log"
    write_log(path, table_frames(df, load_database()))
    got = read_recording(path)
    t = got.trace.time_s
    # Held at 1 Hz from frames every 20-100 ms: within one sample of the table, and the DBC's
    # 0.1 K resolution on the coolant.
    meas = np.interp(t, rec.trace.time_s, rec.measured_K["coolant_engine_out_degC"])
    assert np.max(np.abs(got.measured_K["coolant_engine_out_degC"][1:] - meas[1:])) < 0.35
    assert got.trace.engine_speed_rad_s.max() == pytest.approx(
        rec.trace.engine_speed_rad_s.max(), rel=0.01
    )


def _with_residual(setup, rec, cand, residual_K):
    """The recording with its measurement replaced by the model plus a known residual."""
    model_K = ft.predict(setup, cand, rec).model_K["coolant_engine_out_degC"]
    meas = {"coolant_engine_out_degC": model_K - residual_K}
    return Recording(rec.name, rec.trace, meas, rec.signals)


def test_effective_samples_follow_the_residuals_correlation_time(vehicle):
    setup = plant_setup(vehicle, 2.0)
    rec = plant.run_plant(vehicle, "nedc", 20.0).recording
    cand = ft.Candidate(cp.defaults())
    t = rec.trace.time_s
    white = np.random.default_rng(0).normal(0.0, 0.1, len(t))
    n_white = loop.n_effective(setup, cand, [_with_residual(setup, rec, cand, white)], CH)
    # White residual: one independent sample per CORRELATION_TIME_S, the floor.
    assert n_white == pytest.approx(rec.duration_s / loop.CORRELATION_TIME_S, rel=1e-6)
    # A residual held for minutes (a 1200 s square wave) counts a few times only.
    held = np.where((t // 600) % 2 == 0, 0.5, -0.5)
    n_held = loop.n_effective(setup, cand, [_with_residual(setup, rec, cand, held)], CH)
    assert 1.0 < n_held < 0.2 * n_white


def test_jittered_draws_are_reproducible_small_and_inside_the_bounds():
    zs = loop.draws(4)
    assert zs == loop.draws(4)  # the same draws for every candidate of a loop
    cand = ft.Candidate(cp.defaults(), (SensorLag((0.0,)), EFFECTS["cabin_heater"]((1000.0,))))
    for z in zs:
        j = loop.jittered(cand, z)
        assert j.values["thermostat_offset_K"] != 0.0
        assert abs(j.values["thermostat_offset_K"]) < 5 * loop.JITTER["thermostat_offset_K"]
        assert j.values["heat_input_scale"] == pytest.approx(1.0, rel=5 * loop.JITTER["multiplier"])
        # Bounds hold: a lag at 0 stays at 0, a heater at its upper bound stays there.
        assert j.effects[0].values == (0.0,)
        assert j.effects[1].values[0] <= 1000.0


# A round's figures for one candidate, as the loop measured them on the reference plant's EGR
# data (calibration NEDC+WLTC at 15 degC and cruise + stop-start at 5 degC; validation WLTC +
# stop-start at 25 degC and a cold NEDC; numpy's AVX2 code). Validation figures are scores,
# `plain` the plain RMSE; reference: the round's current model; ablated: effect switched off.
EGR_ROUND = {
    "k": 1, "n_eff": 7.7, "n_eff_cal": 74.6, "reference_score": 0.920, "reference_plain": 0.891,
    "reference_cal": 0.495,
}  # fmt: skip


def _figures(**kw):
    return loop.Figures(**{**EGR_ROUND, **kw})


def test_an_effect_the_validation_cannot_tell_from_the_base_parameters_earns_on_calibration():
    # The EGR candidate: at part load its heat is the heat input's scale on the validation
    # routes, so the baseline (heat input 1.24) validates as well; on calibration it takes
    # the RMSE from 0.495 to 0.323 K, and switched off it loses both fits.
    egr = _figures(score=0.939, ablated_score=1.992, plain=0.840, cal=0.323, ablated_cal=1.554)
    assert egr.bic > 0  # no validation evidence
    assert egr.cal_bic < 0
    assert egr.evidence() == "calibration"
    # The same figures with the validation refuting it by more than the minimum gain: none.
    refuted = dataclasses.replace(egr, score=0.920 + loop.MIN_GAIN_K + 0.01)
    assert refuted.evidence() is None
    # Nor may its plain validation RMSE rise at all (0.891 K the current model's).
    assert dataclasses.replace(egr, plain=0.90).evidence() is None


def test_calibration_evidence_is_refuted_by_a_validation_loss_that_would_count_as_a_gain():
    # Round 2 of the cabin-heater row (AVX2 numerics), after the heater was added: a surface
    # convection the plant lacks takes the calibration 0.516 -> 0.392 K (24 %) and carries it
    # (0.757 K switched off), but its validation score rises 0.796 -> 0.878 K, 10.3 %: more
    # than the relative minimum gain, although less than the absolute one. (Its plain RMSE was
    # not logged; set to the current model's, so that the score alone decides.)
    surface = _figures(
        reference_score=0.796, reference_cal=0.516, score=0.878, ablated_score=1.262,
        plain=0.891, cal=0.392, ablated_cal=0.757,
    )  # fmt: skip
    assert surface.cal <= (1 - loop.CAL_GAIN) * surface.reference_cal
    assert surface.score - surface.reference_score < loop.MIN_GAIN_K
    assert surface.evidence() is None
    # A rise of 2 % with the same calibration figures does not refute it.
    assert dataclasses.replace(surface, score=0.812).evidence() == "calibration"


def test_calibration_evidence_needs_the_effect_itself_to_carry_the_gain():
    # A cabin heater of 0.001 W/K: its refit landed 16 % lower on calibration (and far lower
    # on validation) by the base values alone; switched off it is the same model.
    cabin = _figures(score=0.431, ablated_score=0.431, plain=0.401, cal=0.414, ablated_cal=0.414)
    assert cabin.evidence() is None
    # Even with a calibration gain above CAL_GAIN the own-gain tests reject it.
    assert dataclasses.replace(cabin, cal=0.35, ablated_cal=0.35).evidence() is None
    # A sensor lag of 1.4 s: 21 % on calibration, but switched off it validates only
    # 0.058 K worse, below the minimum gain.
    lag = _figures(score=0.820, ablated_score=0.878, plain=0.745, cal=0.389, ablated_cal=0.496)
    assert lag.evidence() is None
    # Below CAL_GAIN on calibration the validation must show the gain.
    small = _figures(score=0.900, ablated_score=1.5, plain=0.85, cal=0.42, ablated_cal=1.2)
    assert small.cal <= (1 - loop.MIN_GAIN) * small.reference_cal
    assert small.cal > (1 - loop.CAL_GAIN) * small.reference_cal
    assert small.evidence() is None


def test_validation_evidence_needs_the_minimum_gain():
    # The EGR candidate of the AVX-512 numerics: validation score 1.059 -> 0.731 K.
    validated = _figures(
        reference_score=1.059, reference_plain=0.99, score=0.731, ablated_score=1.513,
        plain=0.73, cal=0.39, ablated_cal=1.4,
    )  # fmt: skip
    assert validated.evidence() == "validation"
    # A gain of 0.09 K is below MIN_GAIN_K, with a calibration gain below CAL_GAIN: none.
    short = dataclasses.replace(validated, score=0.969, cal=0.45, reference_cal=0.47)
    assert short.evidence() is None
    # A candidate that does not lower the calibration residual has not found the effect.
    assert dataclasses.replace(validated, cal=0.5, reference_cal=0.49).evidence() is None


def test_the_report_marks_parameters_at_their_bounds():
    assert cp.parameter_bounds("heat_input_scale") == (0.3, 3.0)
    assert cp.parameter_bounds("cold_oil_friction.gain") == (0.0, 5.0)
    values = {"heat_input_scale": 3.0, "htc_coolant": 1.0, "thermostat_offset_K": -14.9,
              "cold_oil_friction.gain": 4.996, "sensor_lag.time_constant_s": 30.0}  # fmt: skip
    # Within a thousandth of the range: the Toyota's gain of 4.996 of 5 is at its bound.
    assert cp.at_bound(values) == ["heat_input_scale", "cold_oil_friction.gain"]
    # The tolerance is of each parameter's range: 0.1 K of the offset's 30 K is within 0.5 %.
    assert cp.at_bound(values, rel=5e-3) == [
        "heat_input_scale", "thermostat_offset_K", "cold_oil_friction.gain"]  # fmt: skip
