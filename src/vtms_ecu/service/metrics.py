"""Optional Prometheus metrics of the running service, served on 127.0.0.1 only.

Off by default (``metrics = false``). The daemon imports this module, and so
``prometheus_client``, only when metrics are on: with them off the process has no listening
socket and does not pay for the import.

Nothing here runs in the real-time loop. The daemon hands over a ``snapshot`` callable; each
scrape (in the HTTP server's thread) calls it once and turns the :class:`MetricsSnapshot` into
metric families. ``snapshot`` must therefore return copies (``dict(counters)``), never live
objects that the loop mutates.

Metrics (``vtms_`` prefix; SI units as Prometheus names them)::

    vtms_loop_lag_seconds                      gauge    lag of the last tick behind its deadline
    vtms_loop_lag_max_seconds                  gauge    largest lag since start
    vtms_ticks_total                           counter  model steps done
    vtms_deadline_misses_total                 counter  ticks started after their deadline
    vtms_frames_total{message,cause}           counter  input frames by message and verdict
    vtms_qualifier{signal}                     gauge    0 valid, 1 degraded, 2 substitute, 3 n/a
    vtms_service_mode                          gauge    0 init, 1 normal, 2 degraded, 3 fallback
    vtms_service_mode_state{vtms_service_mode} stateset the mode by name
    vtms_fault{flag}                           gauge    1 while the FaultFlags bit is set
    vtms_bus_events_total{event}               counter  bus opens, reopens, bus-off, errors, sent
    vtms_uptime_seconds                        gauge    time since the service started
    process_*                                  the process's CPU, memory and file descriptors
"""

from __future__ import annotations

import logging
import socketserver
import threading
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

from prometheus_client import CollectorRegistry, ProcessCollector, make_wsgi_app
from prometheus_client.core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    Metric,
    StateSetMetricFamily,
)
from prometheus_client.registry import Collector

from vtms_ecu.canio.faults import FaultFlag, ServiceMode
from vtms_ecu.errors import ConfigError

from .outputs import QUALIFIED_SIGNALS

if TYPE_CHECKING:
    from vtms_ecu.service.daemon import Daemon

__all__ = [
    "METRICS_ADDRESS",
    "MetricsServer",
    "MetricsSnapshot",
    "attach_metrics",
    "snapshot_of",
    "start_metrics",
]

#: The endpoint listens on the loopback address only; it is not configurable on purpose.
METRICS_ADDRESS = "127.0.0.1"

#: How often the server thread looks for a stop request: bounds the time close() takes.
POLL_INTERVAL_S = 0.05

log = logging.getLogger(__name__)
_EMPTY: Mapping = MappingProxyType({})


@dataclass(frozen=True)
class MetricsSnapshot:
    """What the service reports, read at each scrape."""

    loop_lag_s: float = 0.0
    loop_lag_max_s: float = 0.0
    ticks: int = 0
    deadline_misses: int = 0
    #: (message name, cause) -> count; cause is the E2E verdict name ("ok", "wrong_crc", ...)
    frames: Mapping[tuple[str, str], int] = field(default_factory=lambda: _EMPTY)
    #: signal name (the DBC's, without "Qual") -> Qualifier value
    qualifiers: Mapping[str, int] = field(default_factory=lambda: _EMPTY)
    mode: int = int(ServiceMode.INIT)
    faults: int = 0
    #: bus event ("reopens", "bus_off", "send_errors", "sent", ...) -> count
    bus: Mapping[str, int] = field(default_factory=lambda: _EMPTY)
    uptime_s: float = 0.0


class ServiceCollector(Collector):
    """Turns one :class:`MetricsSnapshot` per scrape into metric families."""

    def __init__(self, snapshot: Callable[[], MetricsSnapshot]) -> None:
        self._snapshot = snapshot

    def collect(self) -> Iterator[Metric]:
        try:
            snap = self._snapshot()
        except Exception:  # a scrape must never take the service down
            log.exception("metrics snapshot failed")
            return
        yield GaugeMetricFamily(
            "vtms_loop_lag_seconds", "Lag of the last tick behind its deadline", snap.loop_lag_s
        )
        yield GaugeMetricFamily(
            "vtms_loop_lag_max_seconds", "Largest tick lag since start", snap.loop_lag_max_s
        )
        yield CounterMetricFamily("vtms_ticks", "Model steps done", snap.ticks)
        yield CounterMetricFamily(
            "vtms_deadline_misses", "Ticks started after their deadline", snap.deadline_misses
        )
        frames = CounterMetricFamily(
            "vtms_frames", "Input frames by message and verdict", labels=("message", "cause")
        )
        for (message, cause), count in sorted(snap.frames.items()):
            frames.add_metric((message, cause), count)
        yield frames
        qualifiers = GaugeMetricFamily(
            "vtms_qualifier",
            "Qualifier of each virtual temperature: 0 valid, 1 degraded, 2 substitute, 3 n/a",
            labels=("signal",),
        )
        for signal, value in sorted(snap.qualifiers.items()):
            qualifiers.add_metric((signal,), value)
        yield qualifiers
        yield GaugeMetricFamily(
            "vtms_service_mode",
            "Service mode: 0 init, 1 normal, 2 degraded, 3 fallback",
            snap.mode,
        )
        yield StateSetMetricFamily(
            "vtms_service_mode_state",
            "Service mode by name",
            {m.name.lower(): m.value == snap.mode for m in ServiceMode},
        )
        faults = GaugeMetricFamily(
            "vtms_fault", "1 while the FaultFlags bit is set", labels=("flag",)
        )
        for flag in FaultFlag:
            faults.add_metric((flag.name or str(flag.value),), 1 if snap.faults & flag else 0)
        yield faults
        bus = CounterMetricFamily(
            "vtms_bus_events", "Bus opens, reopens, bus-off, errors, frames sent", labels=("event",)
        )
        for event, count in sorted(snap.bus.items()):
            bus.add_metric((event,), count)
        yield bus
        yield GaugeMetricFamily(
            "vtms_uptime_seconds", "Time since the service started", snap.uptime_s
        )


class _Server(socketserver.ThreadingMixIn, WSGIServer):
    daemon_threads = True


class _QuietHandler(WSGIRequestHandler):
    def log_message(self, format: str, *args: object) -> None:
        log.debug("metrics request: " + format, *args)


class MetricsServer:
    """A running endpoint; :meth:`close` stops it within about POLL_INTERVAL_S (idempotent)."""

    def __init__(self, registry: CollectorRegistry, port: int) -> None:
        self.registry = registry
        try:
            self._httpd = make_server(
                METRICS_ADDRESS,
                port,
                make_wsgi_app(registry),
                server_class=_Server,
                handler_class=_QuietHandler,
            )
        except OSError as exc:
            raise ConfigError(
                f"metrics: cannot listen on {METRICS_ADDRESS}:{port} ({exc.strerror or exc});"
                " under systemd install the drop-in vtms-ecu.service.d/metrics.conf"
                " (it allows AF_INET)"
            ) from exc
        self.address: tuple[str, int] = self._httpd.server_address[:2]  # type: ignore[assignment]
        self._thread = threading.Thread(
            target=self._httpd.serve_forever,
            kwargs={"poll_interval": POLL_INTERVAL_S},
            name="vtms-metrics",
            daemon=True,
        )
        self._thread.start()
        self._lock = threading.Lock()
        self._closed = False

    @property
    def port(self) -> int:
        return self.address[1]

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=2.0)


def start_metrics(port: int, snapshot: Callable[[], MetricsSnapshot]) -> MetricsServer:
    """Serve ``snapshot`` (and the process metrics) on http://127.0.0.1:PORT/metrics.

    ``port`` 0 picks a free port (tests); :attr:`MetricsServer.port` tells which.
    Raises ConfigError when the port cannot be bound (in use, or AF_INET not allowed).
    """
    registry = CollectorRegistry(auto_describe=False)
    registry.register(ServiceCollector(snapshot))
    ProcessCollector(registry=registry)
    server = MetricsServer(registry, port)
    log.info("metrics on http://%s:%d/metrics", *server.address)
    return server


# --- wiring into the daemon ----------------------------------------------------------------

#: How often the loop refreshes the snapshot the scrapes read [ns].
SNAPSHOT_PERIOD_NS = 1_000_000_000


def snapshot_of(daemon: Daemon, uptime_s: float) -> MetricsSnapshot:
    """The daemon's state as metrics; called in the loop's thread (it reads live objects)."""
    counters = daemon.all_counters()
    status = daemon.core.status()
    frames: dict[tuple[str, str], int] = {}
    bus: dict[str, int] = {}
    for key, count in counters.items():
        parts = key.split(".")
        if parts[0] == "rx" and len(parts) == 3:
            frames[(parts[1], parts[2])] = count
        elif parts[0] == "rx" and parts[1] in ("not_input", "error_frame", "remote_frame"):
            frames[("none", parts[1])] = count
        elif parts[0] == "bus" and len(parts) == 2:
            bus[parts[1]] = count
    return MetricsSnapshot(
        loop_lag_s=status.loop_lag_ns / 1e9,
        loop_lag_max_s=counters.get("loop.lag_max_ns", 0) / 1e9,
        ticks=counters.get("tick.count", 0),
        deadline_misses=counters.get("loop.deadline_missed", 0),
        frames=MappingProxyType(frames),
        qualifiers=MappingProxyType(
            {
                signal: int(getattr(status.qualifiers, name))
                for name, signal in QUALIFIED_SIGNALS.items()
            }
        ),
        mode=int(status.mode),
        faults=int(status.faults),
        bus=MappingProxyType(bus),
        uptime_s=uptime_s,
    )


def attach_metrics(daemon: Daemon, port: int) -> MetricsServer:
    """Start the endpoint and hook it into ``daemon``: the loop refreshes the snapshot once a
    second (one reference swap, read by the scrape thread) and the stop closes the endpoint."""
    latest = [MetricsSnapshot()]
    start_ns: list[int] = []
    next_ns = [0]

    def on_tick(core: object, t_ns: int) -> None:
        if not start_ns:
            start_ns.append(t_ns)
        if t_ns >= next_ns[0]:
            next_ns[0] = t_ns + SNAPSHOT_PERIOD_NS
            latest[0] = snapshot_of(daemon, (t_ns - start_ns[0]) / 1e9)

    server = start_metrics(port, lambda: latest[0])
    daemon.add_tick_hook(on_tick)
    daemon.add_stop_hook(lambda core, t_ns: server.close())
    return server
