"""The `replay` task: CAN logs through the service core on the cluster, as `vtms-ecu replay`."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.fleet import store
from vtms_ecu.fleet.runner import run_job
from vtms_ecu.fleet.spec import expand_inputs
from vtms_ecu.recordings import read_recording, table_frames, write_log
from vtms_ecu.replay import replay
from vtms_ecu.service.core import ServiceCore


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory, recordings: list[Path], vehicle) -> list[Path]:
    """The first 200 s of two recordings as CAN logs in two formats, with E2E as sent."""
    folder = tmp_path_factory.mktemp("fleet-logs")
    db = load_database()
    out = []
    for table, suffix in zip(recordings[:2], (".blf", ".log"), strict=True):
        measured = read_recording(table, "generic", vehicle)
        frames = table_frames(measured[measured["time_s"] <= 200.0], db)
        path = folder / f"{table.stem}{suffix}"
        write_log(path, frames)
        out.append(path)
    return out


def test_fleet_replay_of_can_logs_equals_the_single_replay_bit_for_bit(
    tmp_path: Path, logs: list[Path], vehicle, client
) -> None:
    garbage = tmp_path / "garbage.log"
    garbage.write_text("this is not a candump log\n" * 20)
    specs = expand_inputs([*map(str, logs), str(garbage)])
    summary = run_job(client, specs, tmp_path / "out", task="replay").set_index("recording")
    assert summary.loc["garbage", "status"] == "failed"
    assert "garbage.log" in summary.loc["garbage", "reason"]
    ticks = store.read_ticks(tmp_path / "out")
    db = load_database()
    for log in logs:
        alone = replay([log], ServiceCore(db, vehicle)).table
        stored = ticks[ticks["recording"] == log.stem].drop(columns=["recording", "vehicle"])
        pd.testing.assert_frame_equal(stored.reset_index(drop=True), alone, check_exact=True)
        row = summary.loc[log.stem]
        assert row["status"] == "ok"
        assert row["frames_used"] > 0 and row["frames_rejected"] == 0
        assert row["faults"] == ""  # clean traffic: no fault flag in the whole run
