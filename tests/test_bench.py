"""`vtms-ecu bench`: the model benchmark's report shape (figures, targets, JSON, results file),
not timing."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from vtms_ecu.benchmarking import Report, _cell, _commit_phrase
from vtms_ecu.cli.bench import BENCHMARKS, command_line
from vtms_ecu.cli.main import build_parser, main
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


def test_write_docs_renders_the_same_figures_as_the_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "measured" / "model.md"
    main(["bench", "model", "--quick", "--json", "--write-docs", str(target)])
    report = json.loads(capsys.readouterr().out)
    text = target.read_text()
    first = text.splitlines()[0]
    assert first.startswith("<!-- written by `vtms-ecu bench model --quick --write-docs ")
    assert "a quick smoke run: not the figures" in text
    assert "at commit" not in text  # tmp_path is no git checkout
    rows = {
        line.split("|")[1].strip(): line for line in text.splitlines() if line.startswith("| `")
    }
    for check in report["checks"]:
        row = rows[f"`{check['name']}`"]
        assert f"{_cell(check['value'])} {check['unit']}" in row
        assert check["target"] in row
        assert ("pass" if check["passed"] else "**FAIL**") in row
    checked = {c["name"] for c in report["checks"]}
    for key, value in report.items():
        if key not in checked and key not in ("suite", "checks", "passed", "machine"):
            assert f"| {_cell(value)} |" in rows[f"`{key}`"], key


def test_a_results_file_names_its_commit_and_the_environment_that_changes_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def git(*args: str) -> None:
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "x.py").write_text("x = 1\n")
    git("init", "-q")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@example.org", "commit", "-q", "-m", "x")
    head = subprocess.run(
        ["git", "-C", str(tmp_path), "rev-parse", "--short=10", "HEAD"],
        capture_output=True, text=True, check=True,
    ).stdout.strip()  # fmt: skip
    out = tmp_path / "docs" / "x.md"
    assert _commit_phrase(out) == f" at commit `{head}`"
    (tmp_path / "src" / "x.py").write_text("x = 2\n")
    assert _commit_phrase(out) == f" at commit `{head}` with local changes to src/"

    monkeypatch.setenv("VTMS_BENCH_MATRIX", "1")
    monkeypatch.delenv("VTMS_CALIBRATION_WORKERS", raising=False)
    args = build_parser().parse_args(["bench", "calibration", "--quick"])
    assert command_line(args) == "VTMS_BENCH_MATRIX=1 vtms-ecu bench calibration --quick"


def test_a_suite_without_targets_gets_no_empty_target_table() -> None:
    report = Report("recordings")
    report.figures["carobd_files"] = 12
    report.figures["carobd_open_loop_error_rms_K"] = 13.0812
    text = report.to_markdown("vtms-ecu bench recordings")
    assert "| target |" not in text and "smoke run" not in text
    assert (
        "| `carobd_files` | 12 |" in text and "| `carobd_open_loop_error_rms_K` | 13.08 |" in text
    )
