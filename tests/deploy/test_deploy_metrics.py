"""The metrics endpoint: real HTTP on loopback, loopback only, gone when closed."""

from __future__ import annotations

import errno
import socket
import subprocess
import sys
import urllib.request
from collections.abc import Iterator

import pytest

pytest.importorskip("prometheus_client")

from vtms_ecu.canio.faults import FaultFlag, Qualifier, ServiceMode
from vtms_ecu.errors import ConfigError
from vtms_ecu.service.metrics import MetricsSnapshot, start_metrics

SNAPSHOT = MetricsSnapshot(
    loop_lag_s=0.0012,
    loop_lag_max_s=0.004,
    ticks=1234,
    deadline_misses=2,
    frames={("EngineData", "ok"): 500, ("EngineData", "wrong_crc"): 3},
    qualifiers={"StagnantCoolantTemp": int(Qualifier.DEGRADED), "ValveBridgeTemp": 0},
    mode=int(ServiceMode.DEGRADED),
    faults=int(FaultFlag.COOLANT_DATA_TIMEOUT | FaultFlag.LOOP_OVERRUN),
    uptime_s=42.0,
)


@pytest.fixture
def server() -> Iterator:
    srv = start_metrics(0, lambda: SNAPSHOT)
    yield srv
    srv.close()


def scrape(host: str, port: int) -> str:
    with urllib.request.urlopen(f"http://{host}:{port}/metrics", timeout=5) as response:
        assert response.status == 200
        return response.read().decode()


def samples(text: str) -> dict[str, float]:
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, _, value = line.rpartition(" ")
            out[name] = float(value)
    return out


def connect_refused(host: str, port: int, family: int = socket.AF_INET) -> bool:
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.settimeout(2)
        try:
            s.connect((host, port))
        except ConnectionRefusedError:
            return True
        except OSError as exc:  # no such address family / route here: not an answer either
            return exc.errno in (errno.EADDRNOTAVAIL, errno.ENETUNREACH, errno.EAFNOSUPPORT)
        return False


def test_scrape_on_loopback_reports_the_snapshot(server) -> None:
    assert server.address[0] == "127.0.0.1"
    got = samples(scrape("127.0.0.1", server.port))
    assert got["vtms_loop_lag_seconds"] == pytest.approx(0.0012)
    assert got["vtms_loop_lag_max_seconds"] == pytest.approx(0.004)
    assert got["vtms_ticks_total"] == 1234
    assert got["vtms_deadline_misses_total"] == 2
    assert got['vtms_frames_total{cause="wrong_crc",message="EngineData"}'] == 3
    assert got['vtms_frames_total{cause="ok",message="EngineData"}'] == 500
    assert got['vtms_qualifier{signal="StagnantCoolantTemp"}'] == 1
    assert got["vtms_service_mode"] == 2
    assert got['vtms_service_mode_state{vtms_service_mode_state="degraded"}'] == 1
    assert got['vtms_service_mode_state{vtms_service_mode_state="normal"}'] == 0
    assert got['vtms_fault{flag="COOLANT_DATA_TIMEOUT"}'] == 1
    assert got['vtms_fault{flag="LOOP_OVERRUN"}'] == 1
    assert got['vtms_fault{flag="ENGINE_DATA_TIMEOUT"}'] == 0
    assert got["process_resident_memory_bytes"] > 0


def test_each_scrape_reads_a_fresh_snapshot() -> None:
    ticks = iter(range(1, 100))
    srv = start_metrics(0, lambda: MetricsSnapshot(ticks=next(ticks)))
    try:
        first = samples(scrape("127.0.0.1", srv.port))["vtms_ticks_total"]
        second = samples(scrape("127.0.0.1", srv.port))["vtms_ticks_total"]
    finally:
        srv.close()
    assert second > first


def test_other_addresses_of_this_host_get_no_answer(server) -> None:
    # All of 127/8 reaches this host; a socket bound to 0.0.0.0 would answer on 127.0.0.2.
    assert connect_refused("127.0.0.2", server.port)
    assert connect_refused("::1", server.port, socket.AF_INET6)
    lan = _non_loopback_ipv4()
    if lan is not None:
        assert connect_refused(lan, server.port)


def test_closed_endpoint_no_longer_answers() -> None:
    srv = start_metrics(0, lambda: SNAPSHOT)
    port = srv.port
    scrape("127.0.0.1", port)
    srv.close()
    srv.close()  # idempotent
    assert connect_refused("127.0.0.1", port)


def test_a_failing_snapshot_does_not_break_the_endpoint(caplog) -> None:
    def broken() -> MetricsSnapshot:
        raise RuntimeError("boom")

    srv = start_metrics(0, broken)
    try:
        got = samples(scrape("127.0.0.1", srv.port))
    finally:
        srv.close()
    assert "vtms_ticks_total" not in got
    assert got["process_resident_memory_bytes"] > 0  # the process metrics still come
    assert "metrics snapshot failed" in caplog.text


def test_port_in_use_is_a_config_error(server) -> None:
    with pytest.raises(ConfigError, match=f"127.0.0.1:{server.port}"):
        start_metrics(server.port, lambda: SNAPSHOT)


def test_configuration_and_cli_do_not_import_prometheus_client() -> None:
    code = (
        "import sys, vtms_ecu.config, vtms_ecu.cli.main, vtms_ecu.cli.config;"
        "sys.exit('prometheus_client' in sys.modules)"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def _non_loopback_ipv4() -> str | None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.connect(("192.0.2.1", 9))  # TEST-NET-1: a UDP connect sends nothing
        except OSError:
            return None
        address = s.getsockname()[0]
    return None if address.startswith("127.") else address
