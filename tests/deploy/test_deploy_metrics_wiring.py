"""Metrics wired into the real loop: Daemon on python-can's virtual bus and a fake clock.

Frames arrive from a second virtual-bus client at scheduled fake times, the endpoint is
scraped from inside the run (at a scheduled time), and the loop's stop closes the endpoint.
"""

from __future__ import annotations

import socket
import threading
import urllib.request

import can
import pytest

pytest.importorskip("prometheus_client")

from vtms_ecu.canio.codec import make_encoder
from vtms_ecu.canio.faults import ServiceMode
from vtms_ecu.config import load_config
from vtms_ecu.service.clock import FakeClock
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.service.daemon import BusLink, BusSpec, Daemon, open_bus
from vtms_ecu.service.metrics import SNAPSHOT_PERIOD_NS, attach_metrics

MS = 1_000_000
ENGINE = {"EngineSpeed": 2000.0, "BMEP": 8.0, "EngineRunning": 1}


def samples(text: str) -> dict[str, float]:
    return {
        line.rpartition(" ")[0]: float(line.rpartition(" ")[2])
        for line in text.splitlines()
        if line and not line.startswith("#")
    }


def test_scrape_during_a_run_sees_frames_by_cause_and_the_loop(request) -> None:
    channel = f"deploy-wiring-{request.node.name}"
    config = load_config(env={}, cli={"interface": "virtual", "channel": channel})
    core = ServiceCore.from_config(config)
    clock = FakeClock()
    link = BusLink(lambda: open_bus(BusSpec.from_config(config, None)), clock)
    link.open()
    daemon = Daemon(core, link, clock)
    server = attach_metrics(daemon, 0)
    port = server.port

    vehicle = can.Bus(interface="virtual", channel=channel)
    encoder = make_encoder(core.db, "EngineData")
    good = encoder.encode(ENGINE)
    bad_crc = bytearray(encoder.encode(ENGINE))
    bad_crc[0] ^= 0xFF  # the CRC byte of the E2E header
    send = lambda data: vehicle.send(  # noqa: E731
        can.Message(arbitration_id=encoder.frame_id, is_extended_id=False, data=bytes(data))
    )
    scraped: list[str] = []

    def scrape() -> None:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as r:
            scraped.append(r.read().decode())

    clock.call_at(5 * MS, lambda: send(good))
    clock.call_at(15 * MS, lambda: send(bad_crc))
    clock.call_at(2_200 * MS, scrape)
    try:
        assert daemon.run(threading.Event(), until_ns=2_500 * MS) == 0
    finally:
        vehicle.shutdown()
        server.close()

    got = samples(scraped[0])
    assert got['vtms_frames_total{cause="initial",message="EngineData"}'] == 1
    assert got['vtms_frames_total{cause="wrong_crc",message="EngineData"}'] == 1
    # The snapshot is the one of the last refresh before the scrape: the tick at 2.0 s
    # (ticks at 0, 0.1, ..., 2.0 s), refreshed once per SNAPSHOT_PERIOD_NS.
    assert SNAPSHOT_PERIOD_NS == 1_000 * MS
    assert got["vtms_ticks_total"] == 21
    assert got["vtms_uptime_seconds"] == pytest.approx(2.0)
    mode = ServiceMode(int(got["vtms_service_mode"]))  # whatever supervision decided ...
    state = 'vtms_service_mode_state{vtms_service_mode_state="%s"}'
    assert got[state % mode.name.lower()] == 1  # ... the state set says the same
    assert sum(got[state % m.name.lower()] for m in ServiceMode) == 1
    assert got['vtms_qualifier{signal="StagnantCoolantTemp"}'] in (0, 1, 2, 3)
    assert got['vtms_bus_events_total{event="sent"}'] > 0
    with socket.socket() as s:  # the daemon's stop closed the endpoint
        assert s.connect_ex(("127.0.0.1", port)) != 0
