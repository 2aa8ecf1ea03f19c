"""`vtms-ecu calibrate` end to end on plant recordings written as generic CSV tables."""

from __future__ import annotations

import json
import platform

import numpy as np
import pandas as pd
import pytest

from vtms_ecu.calibration import plant
from vtms_ecu.cli.main import main
from vtms_ecu.model.effects import EFFECTS
from vtms_ecu.vehicle import load_vehicle, reference_vehicle_path

KEYS = ("channels", "datasets", "baseline", "final", "suspects", "effects_tested",
        "effects_added", "vehicle_file")  # fmt: skip


def _write(tmp_path, vehicle, route, ambient, seed, effects=(), name=None):
    run = plant.run_plant(vehicle, route, ambient, effects, seed)
    path = tmp_path / f"{name or f'{route}_{ambient:g}'}.csv"
    pd.DataFrame(run.recording.signals).to_csv(path, index=False)
    return path


@pytest.mark.slow
def test_calibrate_writes_report_plots_and_a_loadable_vehicle_file(tmp_path, capsys):
    vehicle = load_vehicle()
    cal = _write(tmp_path, vehicle, "nedc", 15.0, 1)
    val = _write(tmp_path, vehicle, "stopstart", 25.0, 2)
    out = tmp_path / "out"
    rc = main([
        "calibrate", str(cal), "--validate", str(val), "--vehicle", str(reference_vehicle_path()),
        "--out", str(out), "--quick", "--effects", "sensor_lag", "cabin_heater", "--rounds", "1",
        "--dt", "4", "--workers", "2",
    ])  # fmt: skip
    assert rc == 0
    rep = json.loads((out / "report.json").read_text())
    for key in KEYS:
        assert key in rep
    assert rep["datasets"] == {"calibration": [cal.stem], "validation": [val.stem]}
    for part in ("baseline", "final"):
        m = rep[part]["metrics"]["validation"]["coolant_engine_out_degC"]
        assert set(m) >= {"rmse_K", "mae_K", "max_abs_K"}
        assert rep[part]["parameters"]["heat_input_scale"] > 0
        # One recording per role: its own figures are the role's pooled ones.
        per = rep[part]["per_recording"]
        assert set(per) == {"calibration", "validation"}
        assert list(per["validation"]) == [val.stem]
        assert per["validation"][val.stem]["coolant_engine_out_degC"] == m
    assert set(rep["final"]["at_bound"]) <= set(rep["final"]["parameters"])
    assert "| at bound |" in (out / "report.md").read_text()
    assert {t["name"] for t in rep["effects_tested"]} == {"sensor_lag", "cabin_heater"}
    # Every candidate refitted says on which data it was significant, if on any; an added
    # effect was significant on one of them.
    for t in rep["effects_tested"]:
        if t["validation_rmse_K"] is not None:
            assert t["evidence"] in ("validation", "calibration", None)
            assert (t["evidence"] is not None) == t["significant"]
            assert not t["accepted"] or t["significant"]
    # Every recording's own warm-up heat, in both roles (both are cold starts).
    agree = rep["recording_consistency"]
    assert [r["recording"] for r in agree["recordings"]] == [cal.stem, val.stem]
    for r in agree["recordings"]:
        assert r["scale"] > 0 and r["sigma"] > 0 and r["own_rmse_K"] > 0
        assert r["stands_out"] is None  # of two, neither can be named
    assert agree["judged"] == 2 and not agree["disagree"]  # the same plant on both trips
    json.loads((out / "report.json").read_text(), parse_constant=pytest.fail)  # no NaN
    assert "## Do the recordings agree?" in (out / "report.md").read_text()
    # What the result's last bits depend on: numpy's vector code for this CPU among them.
    env = rep["environment"]
    assert env["numpy"] == np.__version__ and env["python"] == platform.python_version()
    assert set(env["numpy_simd_dispatched"]) <= set(np._core._multiarray_umath.__cpu_dispatch__)
    assert f"numpy {np.__version__}" in (out / "report.md").read_text()
    for png in ("measured_vs_model.png", "residual_vs_suspects.png", "recording_consistency.png"):
        assert (out / png).stat().st_size > 1000
    loaded = load_vehicle(rep["vehicle_file"])
    assert [e.name for e in loaded.thermal.effects] == [e["name"] for e in rep["effects_added"]]
    # simulate loads the calibrated file.
    assert main(["simulate", "--vehicle", rep["vehicle_file"], "--cycle", "constant:50:60",
                 "--out", str(tmp_path / "sim")]) == 0  # fmt: skip
    assert "effects added" in capsys.readouterr().out


@pytest.mark.slow
def test_calibrate_names_the_trip_whose_warm_up_heat_stands_out(tmp_path, capsys):
    """Three cold starts at 5 degC; on one the cabin heater ran, which the log does not say."""
    vehicle = load_vehicle()
    heater = (EFFECTS["cabin_heater"]((150.0,)),)
    cal = [_write(tmp_path, vehicle, "nedc", 5.0, 1, name="a"),
           _write(tmp_path, vehicle, "nedc", 5.0, 2, heater, name="heater")]  # fmt: skip
    val = _write(tmp_path, vehicle, "nedc", 5.0, 3, name="c")
    out = tmp_path / "out"
    rc = main([
        "calibrate", *map(str, cal), "--validate", str(val), "--vehicle",
        str(reference_vehicle_path()), "--out", str(out), "--quick", "--effects", "sensor_lag",
        "--rounds", "1", "--dt", "4", "--workers", "1",
    ])  # fmt: skip
    assert rc == 0
    assert "warm-up heat stands out: heater (report.md)" in capsys.readouterr().out
    agree = json.loads((out / "report.json").read_text())["recording_consistency"]
    flags = {r["recording"]: r["stands_out"] for r in agree["recordings"]}
    assert flags == {"a": False, "heater": True, "c": False}


def test_calibrate_fails_with_one_error_line_on_a_bad_channel(tmp_path, capsys):
    vehicle = load_vehicle()
    cal = _write(tmp_path, vehicle, "stopstart", 15.0, 1)
    rc = main(["calibrate", str(cal), "--vehicle", str(reference_vehicle_path()), "--out",
               str(tmp_path / "o"), "--channels", "oil_temp_degC"])  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "oil_temp_degC" in err


@pytest.mark.parametrize("workers", ["0", "300"])
def test_calibrate_fails_with_one_error_line_on_a_bad_worker_count(tmp_path, capsys, workers):
    vehicle = load_vehicle()
    cal = _write(tmp_path, vehicle, "stopstart", 15.0, 1)
    rc = main(["calibrate", str(cal), "--vehicle", str(reference_vehicle_path()), "--out",
               str(tmp_path / "o"), "--workers", workers])  # fmt: skip
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --workers") and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()
