"""A fleet job on a LocalCluster (127.0.0.1): exact results, failures kept to their recording."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pandas as pd

from vtms_ecu.fleet import store
from vtms_ecu.fleet.runner import run_job
from vtms_ecu.fleet.spec import expand_inputs
from vtms_ecu.fleet.tasks import model_task


def _fleet(tmp_path: Path, recordings: list[Path], corrupt: bool = False) -> list[Path]:
    folder = tmp_path / "in"
    folder.mkdir()
    paths = [Path(shutil.copy(p, folder)) for p in recordings]
    if corrupt:
        # A table cut in the middle of a row, as a log whose writer died leaves it.
        text = paths[0].read_text()
        bad = folder / "cut.csv"
        bad.write_text(text[: len(text) // 3] + "12.5,abc,\n")
        paths.append(bad)
    return paths


def test_fleet_results_equal_single_recording_results_bit_for_bit(
    tmp_path: Path, recordings: list[Path], client
) -> None:
    specs = expand_inputs([str(p) for p in _fleet(tmp_path, recordings)])
    summary = run_job(client, specs, tmp_path / "out", task="model")
    assert (summary["status"] == "ok").all(), summary["reason"].tolist()
    ticks = store.read_ticks(tmp_path / "out")
    assert sorted(ticks["recording"].unique()) == sorted(s.id for s in specs)
    for spec in specs:
        alone, alone_summary = model_task(spec)
        stored = ticks[ticks["recording"] == spec.id].drop(columns=["recording", "vehicle"])
        pd.testing.assert_frame_equal(stored.reset_index(drop=True), alone, check_exact=True)
        row = summary.set_index("recording").loc[spec.id]
        assert row["rmse_K"] == alone_summary["rmse_K"]
    # The dataset is an ordinary hive-partitioned Parquet dataset for any reader.
    dataset = pd.read_parquet(tmp_path / "out" / "ticks")
    assert len(dataset) == len(ticks)
    assert set(dataset["vehicle"]) == {summary["vehicle"].iloc[0]}


def test_a_corrupt_recording_fails_alone_with_its_reason(
    tmp_path: Path, recordings: list[Path], client
) -> None:
    specs = expand_inputs([str(p) for p in _fleet(tmp_path, recordings[:2], corrupt=True)])
    summary = run_job(client, specs, tmp_path / "out", task="model").set_index("recording")
    assert summary.loc["cut", "status"] == "failed"
    assert "DataError" in summary.loc["cut", "reason"]
    assert "cut.csv" in summary.loc["cut", "reason"]
    assert (summary.drop(index="cut")["status"] == "ok").all()
    assert not store.partition_dir(tmp_path / "out", "cut").joinpath(store.PART).exists()
    written = store.read_summary(tmp_path / "out")
    assert set(written["recording"]) == {s.id for s in specs}


def test_a_rerun_skips_complete_recordings_and_redoes_the_rest(
    tmp_path: Path, recordings: list[Path], client
) -> None:
    paths = _fleet(tmp_path, recordings[:3])
    specs = expand_inputs([str(p) for p in paths])
    out = tmp_path / "out"
    run_job(client, specs, out, task="model")
    parts = {s.id: store.partition_dir(out, s.id) / store.PART for s in specs}
    stamps = {k: p.stat().st_mtime_ns for k, p in parts.items()}
    # One partition lost its marker (a crash between data and marker); one input changed.
    (store.partition_dir(out, specs[0].id) / store.MARKER).unlink()
    os.utime(paths[1], ns=(1, 1))
    again = run_job(client, specs, out, task="model").set_index("recording")
    assert again["reused"].to_dict() == {specs[0].id: False, specs[1].id: False, specs[2].id: True}
    assert parts[specs[2].id].stat().st_mtime_ns == stamps[specs[2].id]
    assert (again["status"] == "ok").all()
    assert again.loc[specs[2].id, "rmse_K"] > 0  # the stored summary comes back whole
