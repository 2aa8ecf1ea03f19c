"""The real daemon with a state file: a clean stop saves the last state, the next run uses it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vtms_ecu.persistence.fileformat import LoadStatus, encode
from vtms_ecu.persistence.store import read_state

from .conftest import stored

SRC = Path(__file__).resolve().parents[2] / "src"


def _start(path: Path, channel: str) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    cmd = [sys.executable, "-m", "vtms_ecu.cli.main", "run", "--interface", "virtual",
           "--channel", channel, "--state-file", str(path), "--save-period", "10",
           "--log-level", "info"]  # fmt: skip
    return subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE, text=True)


def _until_start_decision(proc: subprocess.Popen[str]) -> list[str]:
    lines = []
    assert proc.stderr is not None
    for line in proc.stderr:  # blocks until the daemon has decided how to start
        lines.append(line)
        if "start: " in line:
            break
    return lines


@pytest.mark.slow
def test_sigterm_saves_the_final_state_and_the_next_start_reads_it(tmp_path, vehicle, hot_state):
    # No vehicle on these buses, so no coolant value: the service starts only because a
    # stored state is there to start from (unchecked).
    path = tmp_path / "state.json"
    path.write_bytes(encode(stored(vehicle, hot_state)))
    first = _start(path, "stop1")
    _until_start_decision(first)
    stop_ns = time.time_ns()
    first.send_signal(signal.SIGTERM)
    _, err = first.communicate(timeout=30)
    assert first.returncode == 0, err[-800:]
    d = read_state(path, vehicle_id=vehicle.id, vehicle_digest=vehicle.digest, now_wall_ns=None)
    assert d.status is LoadStatus.OK
    # Saved at the stop, not only by the periodic save at the start (period 10 s here).
    assert d.stored.saved_wall_time_ns >= stop_ns

    second = _start(path, "stop2")
    lines = _until_start_decision(second)
    second.send_signal(signal.SIGTERM)
    _, err = second.communicate(timeout=30)
    assert second.returncode == 0, err[-800:]
    text = "".join(lines)
    assert f"state file {path}: ok" in text
    assert "start: unchecked" in text  # no coolant on this bus: restored, not checked
    after = read_state(path, vehicle_id=vehicle.id, vehicle_digest=vehicle.digest, now_wall_ns=None)
    assert after.stored.sequence > d.stored.sequence  # the sequence goes on across runs
