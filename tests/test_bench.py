"""`vtms-ecu bench`: the model benchmark's report shape (figures, targets, JSON), not timing."""

from __future__ import annotations

import json

import pytest

from vtms_ecu.cli.bench import BENCHMARKS
from vtms_ecu.cli.main import main
from vtms_ecu.model_bench import QUICK_STEPS, TARGET_NEDC_S, TARGET_STEP_MEDIAN_US


def test_bench_json_has_the_model_figures_and_their_targets(
    capsys: pytest.CaptureFixture[str],
) -> None:
    code = main(["bench", "--json", "--quick"])
    out = capsys.readouterr().out
    report = json.loads(out)  # one JSON object and nothing else
    assert code == (0 if report["passed"] else 1)
    assert report["suite"] == "model"
    assert report["steps"] == QUICK_STEPS
    for key in ("model_step_median_us", "model_step_p99_us", "nedc_simulation_s"):
        assert isinstance(report[key], float) and report[key] > 0.0, key
    assert report["model_step_p99_us"] >= report["model_step_median_us"]
    assert report["real_time_factor"] == pytest.approx(
        report["dt_s"] / (report["model_step_median_us"] * 1e-6)
    )
    assert report["nedc_steps"] == 11800  # 1180 s at dt = 0.1 s
    assert 0.0 < report["engine_running_share"] < 1.0, "the inputs must vary: engine on and off"
    checks = {c["name"]: c for c in report["checks"]}
    assert checks["model_step_median_us"]["target"] == f"<= {TARGET_STEP_MEDIAN_US:g}"
    assert checks["nedc_simulation_s"]["target"] == f"<= {TARGET_NEDC_S:g}"
    for c in checks.values():
        assert c["passed"] == (c["value"] <= float(c["target"].split()[1]))
    assert report["passed"] == all(c["passed"] for c in checks.values())


def test_bench_model_by_name_prints_each_figure_against_its_target(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert BENCHMARKS["model"] == "vtms_ecu.model_bench:run"
    main(["bench", "model", "--quick"])
    out = capsys.readouterr().out
    assert out.startswith("benchmark model")
    lines = [line.split() for line in out.splitlines()]
    verdicts = {words[1]: words[0] for words in lines if words and words[0] in ("PASS", "FAIL")}
    assert set(verdicts) == {"model_step_median_us", "nedc_simulation_s"}
    assert any(words[:1] == ["model_step_p99_us"] for words in lines)
    assert any(words[:1] == ["real_time_factor"] for words in lines)
