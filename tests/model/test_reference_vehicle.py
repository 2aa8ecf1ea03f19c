"""The reference vehicle on the legal cycles, against the 2014 thesis and across step sizes."""

from __future__ import annotations

import numpy as np
import pytest

from vtms_ecu.model.params import NODES, VALVE_BRIDGE
from vtms_ecu.model.simulate import summarize
from vtms_ecu.offline import run_cycle
from vtms_ecu.vehicle import load_vehicle

AMBIENT_K = 293.15


@pytest.fixture(scope="module")
def cold_nedc():
    vehicle = load_vehicle()
    trace, result = run_cycle(vehicle, "nedc", AMBIENT_K, dt_s=0.1)
    return vehicle, trace, result, summarize(result)


def test_cold_nedc_matches_the_thesis(cold_nedc) -> None:
    vehicle, _, _, s = cold_nedc
    # Thesis ch. 4 (cold NEDC at 20 degC, with the hybrid's engine-off phases): 12.5 MJ of heat
    # into the thermal model, 88 % of it stored at the end, thermostat partly open in the last
    # ~300 s. The acceptance bands: +-15 % heat, 70-95 % stored, opening in the last 400 s.
    assert 12.5 * 0.85 <= s["heat_input_MJ"] <= 12.5 * 1.15
    assert 0.70 <= s["stored_fraction"] <= 0.95
    assert s["thermostat_open_s"] is not None
    assert s["duration_s"] - 400.0 <= s["thermostat_open_s"] < s["duration_s"]
    regulating_K = vehicle.thermal.thermostat.heating_temps_K[0]
    assert abs(s["coolant_engine_out_end_degC"] + 273.15 - regulating_K) < 6.0, (
        "near the regulating temperature"
    )
    assert 130.0 <= s["valve_bridge_peak_degC"] <= 250.0


def test_energy_balance_over_the_cycle_closes_to_round_off(cold_nedc) -> None:
    _, _, result, s = cold_nedc
    assert abs(s["energy_balance_error_J"]) < 1e-9 * result.heat_in_J[-1]
    assert s["stored_MJ"] + s["rejected_MJ"] == pytest.approx(s["heat_input_MJ"], rel=1e-9)


def test_step_size_hardly_matters_over_a_cold_nedc() -> None:
    vehicle = load_vehicle()
    _, fine = run_cycle(vehicle, "nedc", AMBIENT_K, dt_s=0.05)
    _, coarse = run_cycle(vehicle, "nedc", AMBIENT_K, dt_s=0.5)
    fine_on_coarse = fine.temps_K[::10]
    assert fine_on_coarse.shape == coarse.temps_K.shape
    worst = np.abs(fine_on_coarse - coarse.temps_K).max(axis=0)
    # The bound: 0.5 K on every node, at every time, over the whole cycle.
    assert worst.max() < 0.5, dict(zip(NODES, worst.round(3), strict=True))


def test_wltc_runs_hotter_than_nedc(cold_nedc) -> None:
    vehicle = load_vehicle()
    _, wltc = run_cycle(vehicle, "wltc", AMBIENT_K, dt_s=0.2)
    s = summarize(wltc)
    assert s["heat_input_MJ"] > cold_nedc[3]["heat_input_MJ"]
    assert wltc.temps_K[:, VALVE_BRIDGE].max() > cold_nedc[2].temps_K[:, VALVE_BRIDGE].max()
