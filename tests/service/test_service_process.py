"""`vtms-ecu run` as a real process (virtual bus): lean imports, readiness, clean SIGTERM."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from vtms_ecu.cli.main import main

SRC = Path(__file__).resolve().parents[2] / "src"
HEAVY = ("scipy", "pandas", "matplotlib")


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("NOTIFY_SOCKET", None)
    return env


def _start(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-X", "importtime", "-m", "vtms_ecu.cli.main", *args],
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
    )


@pytest.mark.parametrize("stop_signal", [signal.SIGTERM, signal.SIGINT], ids=["term", "int"])
def test_daemon_starts_lean_and_stops_cleanly_on_signal(stop_signal) -> None:
    proc = _start("run", "--interface", "virtual", "--channel", "vtms-proc")
    lines = []
    try:
        for line in proc.stderr:  # blocking reads until the loop says it publishes
            lines.append(line)
            if " ready " in line:
                break
        proc.send_signal(stop_signal)
        # The loop sees the stop within one period (100 ms); 1 s is the promise.
        code = proc.wait(timeout=1.0)
        lines += proc.stderr.readlines()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    assert code == 0
    text = "".join(lines)
    assert " stopped " in text
    imported = {
        line.split("|")[-1].strip().split(".")[0] for line in lines if "import time:" in line
    }
    assert not imported & set(HEAVY), f"the daemon imported {imported & set(HEAVY)}"


def test_bad_bus_is_one_error_line(capsys) -> None:
    assert main(["run", "--interface", "no-such-interface", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith("error: interface 'no-such-interface'")


def test_bad_config_is_one_error_line(capsys, monkeypatch) -> None:
    monkeypatch.setenv("VTMS_DT_S", "-1")
    assert main(["run", "--interface", "virtual", "--duration", "0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert "dt_s" in err[0]
