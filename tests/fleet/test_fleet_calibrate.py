"""Fleet calibration: one vehicle fitted to the stacked residuals of several recordings."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vtms_ecu.fleet.calibrate import calibrate_fleet, split, write_results
from vtms_ecu.fleet.generate import write_fleet
from vtms_ecu.fleet.spec import expand_inputs
from vtms_ecu.vehicle import load_vehicle

PLANT_HEAT_SCALE = 1.2


@pytest.mark.slow
def test_fleet_fit_recovers_the_plant_and_adds_no_effect_for_noise(
    tmp_path: Path, vehicle, client
) -> None:
    # The plant is the model with 20 % more wall heat, 0.05 K noise and 0.1 K steps.
    write_fleet(tmp_path / "rec", vehicle, 3, 400.0, seed=3, plant_heat_scale=PLANT_HEAT_SCALE)
    specs = expand_inputs([str(tmp_path / "rec" / "*.csv")])
    cal, val = split(specs)
    assert [s.id for s in val] == ["trip_0002"]
    result = calibrate_fleet(
        client, cal, val, dt_s=2.0, rounds=1, effects=("cabin_heater",), max_nfev=5
    )
    fitted = result.final.candidate.values
    # Short warm-ups pin the heat input down to a few per cent; the other parameters act
    # mostly after the thermostat opens and may take a little of the difference.
    assert fitted["heat_input_scale"] == pytest.approx(PLANT_HEAT_SCALE, abs=0.05)
    errors = result.errors.set_index("recording")
    assert (errors["rmse_K_after"] < 0.5 * errors["rmse_K_before"]).all()
    assert [e["accepted"] for e in result.effects_tested] == [False]
    report = write_results(result, tmp_path / "cal")
    stored = json.loads((tmp_path / "cal" / "report.json").read_text())
    assert stored["datasets"] == {
        "calibration": ["trip_0000", "trip_0001"],
        "validation": ["trip_0002"],
    }
    assert stored["effects_added"] == [] == report["effects_added"]
    after = stored["final"]["metrics"]["validation"]["coolant_engine_out_degC"]["rmse_K"]
    before = stored["baseline"]["metrics"]["validation"]["coolant_engine_out_degC"]["rmse_K"]
    assert after < 0.5 * before
    assert {s["signal"] for s in stored["suspects"]} >= {"vehicle_speed_kmh", "bmep_bar"}
    # One plant behind every trip, the model itself with more heat: each one's own warm-up
    # heat is the fitted one (0.1-0.2 % off in the run that set the bound; 1 % for the noise).
    agree = stored["recording_consistency"]
    assert [r["recording"] for r in agree["recordings"]] == ["trip_0000", "trip_0001", "trip_0002"]
    assert agree["judged"] == 3 and not agree["disagree"]
    for r in agree["recordings"]:
        assert r["scale"] == pytest.approx(1.0, abs=0.01)
    refit = load_vehicle(stored["vehicle_file"])
    assert refit.thermal.heat_input.scale == pytest.approx(
        vehicle.thermal.heat_input.scale * fitted["heat_input_scale"]
    )
    assert refit.thermal.effects == ()
