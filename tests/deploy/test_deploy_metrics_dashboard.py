"""Metrics worth a dashboard, and an endpoint that stays bounded under idle connections.

The gauges come from the real loop: the simulated vehicle drives the daemon on python-can's
virtual bus and a fake clock, and the endpoint is scraped from inside the run. The bound is
shown with 300 idle TCP connections on loopback against the real server.
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time
import urllib.request
from pathlib import Path

import can
import pytest

pytest.importorskip("prometheus_client")

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.config import load_config
from vtms_ecu.errors import ConfigError
from vtms_ecu.service import metrics
from vtms_ecu.service.clock import FakeClock
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.service.daemon import BusLink, BusSpec, Daemon, open_bus
from vtms_ecu.service.metrics import MetricsSnapshot, attach_metrics, start_metrics
from vtms_ecu.service.vehicle_sim import VehicleSim
from vtms_ecu.vehicle import load_vehicle

S = 1_000_000_000
REPO = Path(__file__).resolve().parents[2]
TEMPS = ("StagnantCoolantTemp", "ValveBridgeTemp", "CoolantTempEngineOutModel", "OilTempModel")


def samples(text: str) -> dict[str, float]:
    return {
        line.rpartition(" ")[0]: float(line.rpartition(" ")[2])
        for line in text.splitlines()
        if line and not line.startswith("#")
    }


def scrape(host: str, port: int, timeout: float = 5.0) -> str:
    url = f"http://{host}:{port}/metrics" if ":" not in host else f"http://[{host}]:{port}/metrics"
    with urllib.request.urlopen(url, timeout=timeout) as response:
        return response.read().decode()


def test_temperatures_inputs_and_observer_of_a_running_service(request) -> None:
    channel = f"metrics-dashboard-{request.node.name}"
    config = load_config(env={}, cli={"interface": "virtual", "channel": channel})
    db, vehicle = load_database(), load_vehicle()
    core = ServiceCore(db, vehicle)
    clock = FakeClock()
    link = BusLink(lambda: open_bus(BusSpec.from_config(config, core.can_filters())), clock)
    link.open()
    daemon = Daemon(core, link, clock)
    server = attach_metrics(daemon, 0)
    sim = VehicleSim(db, vehicle, "nedc", 293.15, loop=False)
    bus = can.Bus(interface="virtual", channel=channel)

    def send_inputs() -> None:
        for frame in sim.frames_due(clock.now_ns()):
            bus.send(frame)
        clock.call_at(sim.next_ns(), send_inputs)

    scraped: list[str] = []
    clock.call_at(0, send_inputs)
    clock.call_at(90 * S + S // 2, lambda: scraped.append(scrape("127.0.0.1", server.port)))
    try:
        daemon.run(threading.Event(), until_ns=91 * S)
    finally:
        bus.shutdown()
        server.close()
    got = samples(scraped[0])
    status = core.status()  # at 91 s; the scrape saw the refresh at 90 s: close, not equal
    for name in TEMPS:
        value = got[f'vtms_temperature_celsius{{signal="{name}"}}']
        assert 15.0 < value < 200.0  # a cold NEDC at 20 degC, 90 s in
    oil_K = status.temps_K["temp_oil_K"]
    assert got['vtms_temperature_celsius{signal="OilTempModel"}'] == pytest.approx(
        oil_K - 273.15, abs=1.0
    )  # a second of warm-up apart, 0.1 K per bit
    assert got['vtms_input{input="engine_speed_rad_s"}'] >= 0.0
    assert got['vtms_input{input="temp_ambient_K"}'] == pytest.approx(293.15, abs=0.1)
    assert 0.0 <= got['vtms_input_age_seconds{message="EngineData"}'] < 0.1
    assert math.isfinite(got["vtms_observer_innovation_kelvin"])  # closed loop by 90 s
    assert abs(got["vtms_observer_innovation_kelvin"]) < 2.0
    assert -0.5 <= got["vtms_observer_heat_bias_ratio"] <= 0.5  # the observer's own limit
    assert got["vtms_observer_updates_total"] > 0
    # Each temperature's sigma, as VirtualTempSigma publishes it (0.1 K per bit; the scrape
    # is a second before the status).
    sigmas = dict(zip(TEMPS, status.sigmas_K, strict=True))
    for name in TEMPS:
        value = got[f'vtms_temperature_sigma_kelvin{{signal="{name}"}}']
        assert 0.0 < value == pytest.approx(sigmas[name], abs=0.5), name
    rejected = {k: v for k, v in got.items() if k.startswith("vtms_frames_rejected_total{")}
    assert 'vtms_frames_rejected_total{cause="wrong_crc",message="EngineData"}' in rejected
    assert set(rejected.values()) == {0.0}  # every cause listed, none seen


def test_sigma_and_rejections_by_cause_are_exported() -> None:
    snap = MetricsSnapshot(
        frames={("EngineData", "ok"): 10, ("EngineData", "wrong_crc"): 3},
        sigmas_K={"ValveBridgeTemp": 2.5},
    )
    srv = start_metrics(0, lambda: snap)
    try:
        got = samples(scrape("127.0.0.1", srv.port))
    finally:
        srv.close()
    assert got['vtms_temperature_sigma_kelvin{signal="ValveBridgeTemp"}'] == 2.5
    assert got['vtms_frames_rejected_total{cause="wrong_crc",message="EngineData"}'] == 3
    assert 'vtms_frames_rejected_total{cause="ok",message="EngineData"}' not in got


def test_idle_connections_hold_a_bounded_number_of_threads(monkeypatch) -> None:
    # A connection that never sends its request is closed after the timeout (shortened here);
    # meanwhile at most WORKERS threads serve, and connections beyond the waiting bound are
    # closed at once. Before: one thread per connection, 300 idle ones held 303 threads.
    monkeypatch.setattr(metrics._QuietHandler, "timeout", 0.5)
    srv = start_metrics(0, lambda: MetricsSnapshot(ticks=7))
    before = threading.active_count()
    idle: list[socket.socket] = []
    try:
        for _ in range(300):
            s = socket.socket()
            s.settimeout(2.0)
            try:
                s.connect(("127.0.0.1", srv.port))
            except OSError:
                s.close()
                continue
            idle.append(s)
        time.sleep(0.2)  # the server has accepted what it accepts
        peak = threading.active_count()
        assert peak - before <= metrics.WORKERS
        assert srv._httpd.refused > 0  # beyond the bound: closed at once
        deadline = time.monotonic() + 10.0
        while True:  # the idle ones time out; then a scrape is answered again
            try:
                text = scrape("127.0.0.1", srv.port, timeout=2.0)
                break
            except OSError:
                assert time.monotonic() < deadline, "no answer after the idle connections"
                time.sleep(0.2)
        assert samples(text)["vtms_ticks_total"] == 7
        assert threading.active_count() - before <= metrics.WORKERS
    finally:
        for s in idle:
            s.close()
        srv.close()


def test_the_bind_address_is_configurable_and_loopback_by_default() -> None:
    assert load_config(env={}).metrics_address == "127.0.0.1"
    config = load_config(env={"VTMS_METRICS_ADDRESS": "127.0.0.2"})
    assert config.metrics_address == "127.0.0.2"
    with pytest.raises(ConfigError, match="metrics_address"):
        load_config(env={"VTMS_METRICS_ADDRESS": "localhost:9108"})
    srv = start_metrics(0, lambda: MetricsSnapshot(ticks=3), config.metrics_address)
    try:
        assert samples(scrape("127.0.0.2", srv.port))["vtms_ticks_total"] == 3
        with socket.socket() as s:
            assert s.connect_ex(("127.0.0.1", srv.port)) != 0  # bound to .2 only
    finally:
        srv.close()


def test_the_grafana_dashboard_queries_series_the_endpoint_has() -> None:
    board = json.loads((REPO / "deploy" / "grafana" / "vtms-ecu.json").read_text())
    exprs = [t["expr"] for p in board["panels"] for t in p.get("targets", [])]
    assert exprs
    snap = MetricsSnapshot(
        frames={("EngineData", "wrong_crc"): 1},
        temps_degC=dict.fromkeys(TEMPS, 20.0),
        sigmas_K={"ValveBridgeTemp": 1.0},
        qualifiers={"ValveBridgeTemp": 0},
        inputs={"engine_speed_rad_s": 1.0},
        input_age_s={"EngineData": 0.01},
        bus={"sent": 1},
    )
    srv = start_metrics(0, lambda: snap)
    try:
        names = {k.partition("{")[0] for k in samples(scrape("127.0.0.1", srv.port))}
    finally:
        srv.close()
    for expr in exprs:
        used = {w for w in _words(expr) if w.startswith(("vtms_", "process_"))}
        assert used, expr
        assert used <= names, (expr, used - names)


def _words(expr: str) -> list[str]:
    out, word = [], ""
    for ch in expr + " ":
        if ch.isalnum() or ch == "_":
            word += ch
        else:
            if word:
                out.append(word)
            word = ""
    return out
