"""The metrics of the real daemon (``vtms-ecu run`` on python-can's virtual bus, a process).

On: the endpoint answers on 127.0.0.1 with the loop's figures, on no other address, and is
gone after SIGTERM. Off (the default): nothing listens and prometheus_client is never imported.
Readiness is read from the daemon's own sd_notify READY=1, so no test waits by sleeping.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest
from sd_notify_harness import NotifyListener

pytest.importorskip("prometheus_client")

START_TIMEOUT_S = 30.0  # start-up is ~1-2 s; the bound only keeps a hung start from hanging CI
STOP_TIMEOUT_S = 5.0  # the daemon stops within 1 s


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def refused(host: str, port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(2)
        return s.connect_ex((host, port)) != 0


@pytest.fixture
def daemon(tmp_path: Path, request) -> Iterator[tuple[subprocess.Popen, NotifyListener, int]]:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("VTMS_", "WATCHDOG_"))}
    env.update(request.param)
    env["VTMS_METRICS_PORT"] = str(port)
    env["NOTIFY_SOCKET"] = str(tmp_path / "notify.sock")
    listener = NotifyListener(tmp_path / "notify.sock")
    args = [sys.executable, "-X", "importtime", "-m", "vtms_ecu.cli.main", "run"]
    args += ["--interface", "virtual", "--channel", f"deploy-{port}"]
    proc = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        yield proc, listener, port
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=STOP_TIMEOUT_S)
        listener.close()


def stop(proc: subprocess.Popen, listener: NotifyListener) -> str:
    proc.send_signal(signal.SIGTERM)
    listener.wait_for("STOPPING", STOP_TIMEOUT_S)
    _, err = proc.communicate(timeout=STOP_TIMEOUT_S)
    assert proc.returncode == 0, err.decode()[-2000:]
    return err.decode()


def samples(text: str) -> dict[str, float]:
    return {
        line.rpartition(" ")[0]: float(line.rpartition(" ")[2])
        for line in text.splitlines()
        if line and not line.startswith("#")
    }


@pytest.mark.parametrize("daemon", [{"VTMS_METRICS": "1"}], indirect=True, ids=["on"])
def test_metrics_on_answer_on_loopback_only(daemon) -> None:
    proc, listener, port = daemon
    listener.wait_for("READY", START_TIMEOUT_S)
    with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as response:
        got = samples(response.read().decode())
    assert got["vtms_ticks_total"] >= 1
    assert got["vtms_service_mode"] == 0  # no inputs on this bus: the service stays in init
    assert got['vtms_qualifier{signal="ValveBridgeTemp"}'] == 3  # not available
    assert got['vtms_bus_events_total{event="opens"}'] == 1
    assert "vtms_loop_lag_seconds" in got
    assert refused("127.0.0.2", port)  # bound to 127.0.0.1, not to every address
    stop(proc, listener)
    assert refused("127.0.0.1", port)


@pytest.mark.parametrize("daemon", [{}], indirect=True, ids=["default"])
def test_metrics_off_by_default_no_socket_no_import(daemon) -> None:
    proc, listener, port = daemon
    listener.wait_for("READY", START_TIMEOUT_S)
    assert refused("127.0.0.1", port)
    err = stop(proc, listener)
    imported = {line.rpartition("|")[2].strip() for line in err.splitlines() if "|" in line}
    assert "vtms_ecu.service.daemon" in imported  # -X importtime did report the imports
    assert not {name for name in imported if name.startswith("prometheus_client")}
    assert "vtms_ecu.service.metrics" not in imported
