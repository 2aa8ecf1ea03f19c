"""Optional Prometheus metrics of the running service, on the loopback address by default.

Off by default (``metrics = false``). The daemon imports this module, and so
``prometheus_client``, only when metrics are on: with them off the process has no listening
socket and does not pay for the import. ``metrics_address`` sets where it listens (127.0.0.1
by default; another address exposes the endpoint beyond this host, and a warning says so).

Nothing here runs in the real-time loop. The daemon hands over a ``snapshot`` callable; each
scrape (in a thread of the server's small pool) calls it once and turns the
:class:`MetricsSnapshot` into metric families. ``snapshot`` must therefore return copies
(``dict(counters)``), never live objects that the loop mutates.

The server is bounded: at most :data:`WORKERS` threads answer, a connection that sends no
request within :data:`REQUEST_TIMEOUT_S` is closed, and beyond :data:`MAX_PENDING` waiting
connections new ones are closed at once (a scraper retries at its next interval).

Metrics (``vtms_`` prefix; SI units as Prometheus names them)::

    vtms_temperature_celsius{signal}           gauge    each published virtual temperature
    vtms_temperature_sigma_kelvin{signal}      gauge    its published sigma (when the DBC has
                                                        a <signal>Sigma output signal)
    vtms_qualifier{signal}                     gauge    0 valid, 1 degraded, 2 substitute, 3 n/a
    vtms_input{input}                          gauge    each input as used, SI name and unit
    vtms_input_age_seconds{message}            gauge    age of the last used frame per message
    vtms_observer_innovation_kelvin            gauge    measured - predicted coolant (NaN open
                                                        loop)
    vtms_observer_heat_bias_ratio              gauge    the observer's relative wall-heat error
    vtms_observer_updates_total                counter  measurements used by the observer
    vtms_observer_rejected_total               counter  measurements beyond its gate
    vtms_loop_lag_seconds                      gauge    lag of the last tick behind its deadline
    vtms_loop_lag_max_seconds                  gauge    largest lag since start
    vtms_ticks_total                           counter  model steps done
    vtms_deadline_misses_total                 counter  ticks started after their deadline
    vtms_frames_total{message,cause}           counter  input frames by message and verdict
    vtms_frames_rejected_total{message,cause}  counter  the same, only the causes not used
    vtms_service_mode                          gauge    0 init, 1 normal, 2 degraded, 3 fallback
    vtms_service_mode_state{vtms_service_mode} stateset the mode by name
    vtms_fault{flag}                           gauge    1 while the FaultFlags bit is set
    vtms_bus_events_total{event}               counter  bus opens, reopens, bus-off, errors, sent
    vtms_uptime_seconds                        gauge    time since the service started
    process_*                                  the process's CPU, memory and file descriptors
"""

from __future__ import annotations

import ipaddress
import logging
import math
import socket
import threading
from collections.abc import Callable, Iterator, Mapping
from concurrent.futures import ThreadPoolExecutor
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

from vtms_ecu.canio.e2e import E2EStatus
from vtms_ecu.canio.faults import FaultFlag, ServiceMode
from vtms_ecu.errors import ConfigError

from .outputs import OUTPUT_NODES, QUALIFIED_SIGNALS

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

#: The default address of the endpoint: loopback, this host only.
METRICS_ADDRESS = "127.0.0.1"

#: How often the server thread looks for a stop request: bounds the time close() takes.
POLL_INTERVAL_S = 0.05
#: Threads that answer requests (a scrape takes milliseconds).
WORKERS = 4
#: A connection gets this long to send its request (and each read or write after it) [s].
REQUEST_TIMEOUT_S = 2.0
#: Connections accepted and waiting for a worker; more are closed at once.
MAX_PENDING = 16
#: The E2E causes whose frames are not used.
REJECTED_CAUSES = frozenset(s.value for s in E2EStatus if not s.usable)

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
    #: DBC signal -> the published temperature [degC]
    temps_degC: Mapping[str, float] = field(default_factory=lambda: _EMPTY)
    #: temperature's DBC signal -> its published sigma [K] (the <signal>Sigma output signals)
    sigmas_K: Mapping[str, float] = field(default_factory=lambda: _EMPTY)
    #: SI input name -> value as used (bools as 0/1; absent: not seen)
    inputs: Mapping[str, float] = field(default_factory=lambda: _EMPTY)
    #: input message -> age of its last used frame [s]
    input_age_s: Mapping[str, float] = field(default_factory=lambda: _EMPTY)
    observer_innovation_K: float = math.nan
    observer_heat_bias: float = 0.0
    observer_updates: int = 0
    observer_rejected: int = 0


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
        yield from self._values(snap)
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
        rejected = CounterMetricFamily(
            "vtms_frames_rejected",
            "Input frames not used, by message and cause",
            labels=("message", "cause"),
        )
        for (message, cause), count in sorted(snap.frames.items()):
            frames.add_metric((message, cause), count)
            if cause in REJECTED_CAUSES:
                rejected.add_metric((message, cause), count)
        yield frames
        yield rejected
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

    @staticmethod
    def _values(snap: MetricsSnapshot) -> Iterator[Metric]:
        temps = GaugeMetricFamily(
            "vtms_temperature_celsius", "Published virtual temperature", labels=("signal",)
        )
        for signal, value in sorted(snap.temps_degC.items()):
            temps.add_metric((signal,), value)
        yield temps
        sigmas = GaugeMetricFamily(
            "vtms_temperature_sigma_kelvin",
            "Published sigma of each virtual temperature",
            labels=("signal",),
        )
        for signal, value in sorted(snap.sigmas_K.items()):
            sigmas.add_metric((signal,), value)
        yield sigmas
        inputs = GaugeMetricFamily(
            "vtms_input", "Each input as the service used it (SI name and unit)", labels=("input",)
        )
        for name, value in sorted(snap.inputs.items()):
            inputs.add_metric((name,), value)
        yield inputs
        ages = GaugeMetricFamily(
            "vtms_input_age_seconds", "Age of the last used frame", labels=("message",)
        )
        for message, age in sorted(snap.input_age_s.items()):
            ages.add_metric((message,), age)
        yield ages
        yield GaugeMetricFamily(
            "vtms_observer_innovation_kelvin",
            "Observer innovation: measured minus predicted coolant (NaN in open loop)",
            snap.observer_innovation_K,
        )
        yield GaugeMetricFamily(
            "vtms_observer_heat_bias_ratio",
            "Observer's estimate of the relative wall-heat error",
            snap.observer_heat_bias,
        )
        yield CounterMetricFamily(
            "vtms_observer_updates", "Measurements the observer used", snap.observer_updates
        )
        yield CounterMetricFamily(
            "vtms_observer_rejected",
            "Measurements beyond the observer's innovation gate",
            snap.observer_rejected,
        )


class _PoolServer(WSGIServer):
    """A WSGI server with a small pool of worker threads and a bound on waiting connections.

    (The standard library's ThreadingMixIn starts one thread per connection without limit:
    300 idle connections held 303 threads.)"""

    request_queue_size = 64  # the listen backlog: connections the kernel holds for accept()

    def __init__(self, *args: object, **kwargs: object) -> None:
        self._pool = ThreadPoolExecutor(max_workers=WORKERS, thread_name_prefix="vtms-metrics")
        self._slots = threading.BoundedSemaphore(MAX_PENDING + WORKERS)
        self.refused = 0
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]

    def process_request(self, request: socket.socket, client_address: object) -> None:  # type: ignore[override]
        if not self._slots.acquire(blocking=False):
            self.refused += 1
            self.shutdown_request(request)
            return
        self._pool.submit(self._work, request, client_address)

    def _work(self, request: socket.socket, client_address: object) -> None:
        try:
            self.finish_request(request, client_address)  # type: ignore[arg-type]
        except Exception as exc:  # a timed-out or broken connection: close it, go on
            log.debug("metrics connection %s: %r", client_address, exc)
        finally:
            self.shutdown_request(request)
            self._slots.release()

    def server_close(self) -> None:
        super().server_close()
        self._pool.shutdown(wait=False, cancel_futures=True)


class _PoolServer6(_PoolServer):
    address_family = socket.AF_INET6


class _QuietHandler(WSGIRequestHandler):
    timeout = REQUEST_TIMEOUT_S  # StreamRequestHandler sets it on the connection's socket

    def log_message(self, format: str, *args: object) -> None:
        log.debug("metrics request: " + format, *args)


class MetricsServer:
    """A running endpoint; :meth:`close` stops it within about POLL_INTERVAL_S (idempotent)."""

    def __init__(
        self, registry: CollectorRegistry, port: int, address: str = METRICS_ADDRESS
    ) -> None:
        self.registry = registry
        server_class = _PoolServer6 if ipaddress.ip_address(address).version == 6 else _PoolServer
        try:
            self._httpd = make_server(
                address,
                port,
                make_wsgi_app(registry),
                server_class=server_class,
                handler_class=_QuietHandler,
            )
        except OSError as exc:
            raise ConfigError(
                f"metrics: cannot listen on {address}:{port} ({exc.strerror or exc});"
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


def start_metrics(
    port: int, snapshot: Callable[[], MetricsSnapshot], address: str = METRICS_ADDRESS
) -> MetricsServer:
    """Serve ``snapshot`` (and the process metrics) on http://ADDRESS:PORT/metrics.

    ``port`` 0 picks a free port (tests); :attr:`MetricsServer.port` tells which.
    Raises ConfigError when the port cannot be bound (in use, or AF_INET not allowed).
    """
    registry = CollectorRegistry(auto_describe=False)
    registry.register(ServiceCollector(snapshot))
    ProcessCollector(registry=registry)
    server = MetricsServer(registry, port, address)
    log.info("metrics on http://%s:%d/metrics", *server.address[:2])
    if not ipaddress.ip_address(address).is_loopback:
        log.warning("metrics endpoint on %s: reachable beyond this host", address)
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
    observer = daemon.core.observer_figures()
    inputs = {
        name: float(value)
        for name, value in status.inputs.items()
        if isinstance(value, (int, float, bool)) and value is not None
    }
    temps, sigmas = _published_values(daemon)
    return MetricsSnapshot(
        temps_degC=MappingProxyType(temps),
        sigmas_K=MappingProxyType(sigmas),
        inputs=MappingProxyType(inputs),
        input_age_s=MappingProxyType(
            {m: age / 1e9 for m, age in status.input_age_ns.items() if age is not None}
        ),
        observer_innovation_K=observer["innovation_K"],
        observer_heat_bias=observer["heat_bias"],
        observer_updates=int(observer["updates"]),
        observer_rejected=int(observer["rejected"]),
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


_TEMP_SIGNALS = frozenset(signal for _node, signal in OUTPUT_NODES.values())


def _published_values(daemon: Daemon) -> tuple[dict[str, float], dict[str, float]]:
    """The published temperatures [degC] and any ``<temperature>Sigma`` [K], decoded from the
    latest output frames with the DBC (so a sigma signal shows as soon as the DBC has it)."""
    db = daemon.core.db
    temps: dict[str, float] = {}
    sigmas: dict[str, float] = {}
    for frame in daemon.core.published():
        try:
            values = db.decode_message(frame.arbitration_id, bytes(frame.data), False)
        except Exception:  # not a message of this DBC: nothing to show
            continue
        for name, value in values.items():
            if name in _TEMP_SIGNALS:
                temps[name] = float(value)  # type: ignore[arg-type]
            elif name.endswith("Sigma") and name.removesuffix("Sigma") in _TEMP_SIGNALS:
                sigmas[name.removesuffix("Sigma")] = float(value)  # type: ignore[arg-type]
    return temps, sigmas


def attach_metrics(daemon: Daemon, port: int, address: str = METRICS_ADDRESS) -> MetricsServer:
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

    server = start_metrics(port, lambda: latest[0], address)
    daemon.add_tick_hook(on_tick)
    daemon.add_stop_hook(lambda core, t_ns: server.close())
    return server
