"""`vtms-ecu accuracy` end to end on short plant routes: replay through the service core,
scores against reference and truth, broken thermocouple segments excluded and reported."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from vtms_ecu.cli.main import main
from vtms_ecu.sim import ROUTES, SensorFault, run_route
from vtms_ecu.vehicle import load_vehicle


@pytest.fixture(scope="module")
def tables(tmp_path_factory):
    out = tmp_path_factory.mktemp("plant")
    vehicle = load_vehicle()
    route = ROUTES["urban"](25.0)
    route = dataclasses.replace(route, name="short", speed_kmh=route.speed_kmh[:420])  # 7 min
    faults = {
        "valve_bridge_degC": (SensorFault("open_circuit", 120, 160, 1372.0),),
        "head_jacket_coolant_degC": (SensorFault("stuck", 200, 260),),
        "oil_temp_degC": (SensorFault("gap", 50, 70),),
    }
    faulted, _ = run_route(vehicle, route, dt_s=0.5, faults=faults).write(out, "faulted")
    clean = run_route(vehicle, route, dt_s=0.5).table
    # the jacket thermocouple logged 25 s late, and no truth file beside this one
    clean["head_jacket_coolant_degC"] = np.interp(
        clean["time_s"] - 25, clean["time_s"], clean["head_jacket_coolant_degC"]
    )
    lagged = out / "lagged.csv"
    clean.to_csv(lagged, index=False)
    return faulted, lagged


@pytest.fixture(scope="module")
def report(tables, tmp_path_factory):
    out = tmp_path_factory.mktemp("acc")
    faulted, lagged = tables
    argv = ["accuracy", str(faulted), str(lagged), "--out", str(out), "--by-phase",
            "--channel-map", "coolant_engine_out_degC=CoolantTempEngineOutModel"]  # fmt: skip
    assert main(argv) == 0
    return json.loads((out / "accuracy.json").read_text()), out


def _score(route, output, against):
    (s,) = [x for x in route["scores"] if x["output"] == output and x["against"] == against]
    return s


def test_broken_thermocouple_segments_are_excluded_and_reported(report):
    doc, out = report
    assert doc["command"].startswith("vtms-ecu accuracy ") and "--channel-map" in doc["command"]
    route = doc["routes"][0]
    flags = {(f["column"], f["reason"]): f for f in route["flags"]}
    assert flags[("valve_bridge_degC", "out_of_range")]["samples"] == 40
    assert flags[("head_jacket_coolant_degC", "stuck")]["samples"] == 60
    assert flags[("oil_temp_degC", "gap")]["samples"] == 20
    ref = _score(route, "ValveBridgeTemp", "reference")["phases"]["all"]["all"]
    truth = _score(route, "ValveBridgeTemp", "truth")["phases"]["all"]["all"]
    # 40 s of 10 Hz ticks are not scored against the reference (plus the edge samples)
    assert truth["n"] - ref["n"] >= 400
    # had the 1372 degC readings been scored, the RMSE would be hundreds of K; the reference
    # and the truth give the same error to within the thermocouple's lag and noise
    assert ref["max_abs_K"] < 100
    assert ref["rmse_K"] == pytest.approx(truth["rmse_K"], abs=1.0)
    assert (out / "faulted.png").is_file()


def test_scores_per_phase_and_qualifier_with_sigma_only_when_published(report):
    doc, _ = report
    route = doc["routes"][0]
    assert route["phase_ticks"]["engine_off"] > 0  # the hybrid stops in the urban route
    s = _score(route, "StagnantCoolantTemp", "truth")
    assert set(s["phases"]) == {"all", "warm_up", "hot", "engine_off"}
    assert set(s["phases"]["all"]) == {"all", "0", "1", "2"}
    share = route["qualifier_share"]["ValveBridgeTemp"]
    assert sum(share.values()) == pytest.approx(1.0)
    sigma = route["sigma_available"]["ValveBridgeTemp"]
    m = s["phases"]["all"]["all"]
    assert (m["within_2sigma"] is not None) == sigma
    assert (s["valid_beyond_3sigma"] is not None) == sigma
    # the oil has no qualifier: per-qualifier rows are absent, not invented
    oil = _score(route, "OilTempModel", "truth")
    assert oil["phases"]["all"]["0"] is None and oil["phases"]["all"]["all"]["n"] > 0
    # the channel map adds the production sensor as a reference for the outlet model
    _score(route, "CoolantTempEngineOutModel", "reference")


def test_a_lagging_channel_is_excluded_whole(report):
    doc, _ = report
    route = doc["routes"][1]
    assert route["truth"] is None  # no truth beside it: scored against references only
    lag = route["reference_lag"]["head_jacket_coolant_degC"]
    assert lag["against"] == "coolant_engine_out_degC" and lag["lag_s"] > lag["limit_s"]
    assert _score(route, "StagnantCoolantTemp", "reference")["phases"]["all"]["all"]["n"] == 0
    assert route["reference_lag"]["valve_bridge_degC"]["lag_s"] <= 3.0  # healthy: 1-2 s


def test_text_output_says_what_is_compared_and_n_a_without_sigma(tables, capsys, tmp_path):
    faulted, _ = tables
    assert main(["accuracy", str(faulted), "--channel-map", "x=NoSuchOutput"]) == 2
    assert "COLUMN=OUTPUT" in capsys.readouterr().err
    bare = tmp_path / "bare.csv"
    import pandas as pd

    pd.read_csv(faulted).drop(
        columns=["valve_bridge_degC", "head_jacket_coolant_degC", "oil_temp_degC"]
    ).to_csv(bare, index=False)
    assert main(["accuracy", str(bare)]) == 2
    captured = capsys.readouterr()
    assert "no reference channel" in captured.out
