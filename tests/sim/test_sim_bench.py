"""`vtms-ecu bench plant`: the report's shape (figures, target, JSON), not its timing."""

from __future__ import annotations

import json

from vtms_ecu.cli.main import main
from vtms_ecu.sim.bench import TARGET_WLTC_CPU_S


def test_plant_bench_reports_cpu_time_against_its_target(capsys):
    code = main(["bench", "plant", "--quick", "--json"])
    report = json.loads(capsys.readouterr().out)
    assert report["suite"] == "plant" and code == (0 if report["passed"] else 1)
    (check,) = report["checks"]
    assert check["name"] == "cpu_s_median" and check["target"] == f"<= {TARGET_WLTC_CPU_S:g}"
    assert check["value"] > 0 and report["wall_s_median"] > 0
    assert abs(report["energy_residual_J"]) < 1e-9 * report["energy_throughput_J"] * 3000
