"""The fleet report and the `vtms-ecu fleet` command end to end."""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from vtms_ecu.calibration.consistency import RecordingHeat, summarise
from vtms_ecu.cli.main import main
from vtms_ecu.fleet.report import write_report


def _summary() -> pd.DataFrame:
    return pd.DataFrame(
        [
            {
                "recording": "a",
                "vehicle": "v",
                "status": "ok",
                "reason": "",
                "duration_s": 1800.0,
                "rmse_K": 1.0,
                "max_abs_K": 3.0,
                "ambient_mean_degC": -5.0,
                "warmup_measured_s": 900.0,
                "warmup_model_s": 850.0,
                "faults": "",
                "tags": "",
            },
            {
                "recording": "b",
                "vehicle": "v",
                "status": "ok",
                "reason": "",
                "duration_s": 1800.0,
                "rmse_K": 4.0,
                "max_abs_K": 9.0,
                "ambient_mean_degC": 25.0,
                "warmup_measured_s": 400.0,
                "warmup_model_s": 420.0,
                "faults": "COOLANT_SENSOR_FAULT",
                "tags": "season=summer",
            },
            {"recording": "c", "status": "failed", "reason": "DataError: c.csv: no rows"},
        ]
    )


def test_report_lists_errors_worst_faults_failures_and_warmup(tmp_path: Path) -> None:
    path = write_report(_summary(), tmp_path / "r")
    text = path.read_text()
    assert "3 (2 processed, 1 failed)" in text
    assert "median 2.50 K" in text
    worst = text.index("| b | v | 4.00 | 9.00 | season=summer |")
    assert worst < text.index("| a | v | 1.00 | 3.00 |")
    assert "| COOLANT_SENSOR_FAULT | 1 |" in text
    assert "`c`: DataError: c.csv: no rows" in text
    for png in ("errors.png", "warmup.png"):
        assert (tmp_path / "r" / png).stat().st_size > 1000


def test_fleet_command_replays_reruns_and_reports(
    tmp_path: Path, recordings: list[Path], client, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    # --scheduler: the command joins a running cluster (here the tests' one, on 127.0.0.1).
    address = client.scheduler.address
    argv = ["fleet", "replay", *map(str, recordings[:2]), "--out", str(out), "--task", "model"]
    argv += ["--scheduler", address]
    assert main(argv) == 0
    assert "2 of 2 recordings ok (0 already complete)" in capsys.readouterr().out
    assert main(argv) == 0
    assert "2 of 2 recordings ok (2 already complete)" in capsys.readouterr().out
    assert main(["fleet", "report", str(out)]) == 0
    assert (out / "report" / "report.md").is_file()
    assert main(["fleet", "replay", str(tmp_path / "none*.csv"), "--out", str(out)]) == 2
    assert "error: " in capsys.readouterr().err


def test_report_names_the_recordings_whose_warm_up_heat_stands_out(tmp_path: Path) -> None:
    rows = [RecordingHeat(n, s, 0.02, 1.0, 2.0, 1.0, 2.0) for n, s in
            (("a", 1.0), ("b", 1.03), ("c", 0.7), ("d", 0.98))]  # fmt: skip
    report = {
        "effects_added": [],
        "effects_tested": [],
        "baseline": {"parameters": {}, "metrics": {}},
        "final": {"parameters": {"heat_input_scale": 1.1}, "metrics": {}},
        "suspects": [],
        "recording_consistency": summarise(rows),
    }
    cal = tmp_path / "cal"
    cal.mkdir()
    (cal / "report.json").write_text(json.dumps(report))
    pd.DataFrame({"recording": list("abcd"), "role": ["calibration"] * 4,
                  "rmse_K_before": [2.0] * 4, "rmse_K_after": [1.0] * 4}).to_csv(
        cal / "errors.csv", index=False)  # fmt: skip
    text = write_report(_summary(), tmp_path / "r", cal).read_text()
    assert "4 judged, median 0.990 of the fitted heat; standing out (1): c (0.70)." in text
