"""The live shell around :class:`~vtms_ecu.service.core.ServiceCore`: bus, loop, systemd.

:class:`Daemon` runs a fixed-period loop against absolute deadlines (``next_ns += period``)
on an injected clock: between deadlines it receives with a timeout that ends at the next
deadline; at each deadline it ticks the core with the scheduled time and sends the frames due.
A tick that starts one or more whole periods late skips the lost deadlines (the next step
then covers the whole gap) and counts them as missed; a tick that ends after the next
deadline counts as missed too. Both are reported to the core (``LoopOverrun``), lag goes out
as ``LoopLag`` and into a rate-limited log line.

:class:`BusLink` keeps the bus alive: receive errors, bus-off and repeated send failures close
the bus and reopen it with exponential back-off; a single failed send is counted and dropped.
Nothing the bus does ends the loop; only the stop event does.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import can

from vtms_ecu.canio.dbc import OUTPUT_MESSAGES
from vtms_ecu.config import ServiceConfig
from vtms_ecu.errors import ConfigError

from .clock import Clock
from .core import ServiceCore
from .logfmt import RateLimiter, kv
from .notify import Notifier

__all__ = [
    "BusLink",
    "BusSpec",
    "Daemon",
    "ReceiveTime",
    "open_bus",
    "set_realtime_priority",
]

_log = logging.getLogger(__name__)
_NS = 1_000_000_000
#: Error-frame class bit of a bus-off (linux/can/error.h CAN_ERR_BUSOFF).
_CAN_ERR_BUSOFF = 0x00000040
#: A lag above this is worth a (rate-limited) warning [ns].
LAG_WARN_NS = 10_000_000
#: Period of the status log line (and systemd STATUS=) [ns].
STATUS_PERIOD_NS = 60 * _NS
#: Consecutive failed sends after which the bus is reopened (one second of outputs).
SEND_FAILURES_BEFORE_REOPEN = 20


@dataclass(frozen=True)
class BusSpec:
    """How to open the bus: any python-can interface and channel, CAN FD optional."""

    interface: str = "socketcan"
    channel: str = "vcan0"
    fd: bool = False
    bitrate: int | None = None
    can_filters: tuple[dict[str, int | bool], ...] | None = None

    @classmethod
    def from_config(
        cls, config: ServiceConfig, can_filters: list[dict[str, int | bool]] | None
    ) -> BusSpec:
        return cls(
            config.interface,
            config.channel,
            config.fd,
            config.bitrate,
            tuple(can_filters) if can_filters is not None else None,
        )

    def describe(self) -> str:
        return f"{self.interface}:{self.channel}" + (" fd" if self.fd else "")


def open_bus(spec: BusSpec) -> can.BusABC:
    """Open the bus of ``spec``; ConfigError for an interface python-can does not know."""
    kwargs: dict[str, object] = {"interface": spec.interface, "channel": spec.channel}
    if spec.fd:
        kwargs["fd"] = True
    if spec.bitrate is not None and spec.interface not in ("socketcan", "virtual"):
        kwargs["bitrate"] = spec.bitrate
    if spec.can_filters is not None:
        kwargs["can_filters"] = list(spec.can_filters)
    try:
        return can.Bus(**kwargs)  # type: ignore[arg-type]
    except can.CanInterfaceNotImplementedError as exc:
        raise ConfigError(f"interface {spec.interface!r}: {exc}") from exc


def set_realtime_priority(priority: int) -> bool:
    """Run the calling thread under SCHED_FIFO at ``priority`` (1..99); 0 does nothing.

    Needs CAP_SYS_NICE (root, or systemd's CPUSchedulingPolicy); without it a warning is
    logged and the thread keeps its policy. True if the policy was set.
    """
    if priority <= 0:
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError, ValueError) as exc:
        _log.warning(kv("realtime_priority_refused", priority=priority, error=exc))
        return False
    return True


class BusLink:
    """The bus with reopen and back-off; ``recv``/``send`` never raise for bus trouble."""

    def __init__(
        self,
        factory: Callable[[], can.BusABC],
        clock: Clock,
        *,
        name: str = "bus",
        backoff_min_s: float = 0.1,
        backoff_max_s: float = 5.0,
    ) -> None:
        self._factory = factory
        self._clock = clock
        self.name = name
        self._backoff_min_ns = round(backoff_min_s * _NS)
        self._backoff_max_ns = round(backoff_max_s * _NS)
        self._backoff_ns = self._backoff_min_ns
        self._retry_at_ns = 0
        self._send_failures = 0
        self.bus: can.BusABC | None = None
        self._limiter = RateLimiter(_log)
        self.counters: dict[str, int] = {
            "bus.opens": 0,
            "bus.open_errors": 0,
            "bus.reopens": 0,
            "bus.recv_errors": 0,
            "bus.send_errors": 0,
            "bus.sent": 0,
            "bus.bus_off": 0,
        }

    def open(self) -> None:
        """Open now, at start-up: ConfigError if the bus cannot be opened (fail loudly)."""
        try:
            self.bus = self._factory()
        except ConfigError:
            raise
        except (can.CanError, OSError, ValueError, TypeError) as exc:
            raise ConfigError(f"cannot open CAN bus {self.name}: {exc}") from exc
        self.counters["bus.opens"] += 1

    def ensure(self, now_ns: int) -> bool:
        """True if the bus is open; tries to reopen it when the back-off has passed."""
        if self.bus is not None:
            return True
        if now_ns < self._retry_at_ns:
            return False
        try:
            self.bus = self._factory()
        except (can.CanError, OSError, ValueError) as exc:
            self.counters["bus.open_errors"] += 1
            self._schedule_retry(now_ns)
            self._limiter.log(
                logging.WARNING, "open", now_ns, "bus_open_failed", bus=self.name, error=exc
            )
            return False
        self.counters["bus.opens"] += 1
        self.counters["bus.reopens"] += 1
        self._backoff_ns = self._backoff_min_ns
        self._send_failures = 0
        _log.info(kv("bus_reopened", bus=self.name))
        return True

    def recv(self, timeout_s: float) -> can.Message | None:
        bus = self.bus
        if bus is None:
            return None
        try:
            msg = bus.recv(timeout_s)
        except (can.CanError, OSError, ValueError) as exc:
            self.counters["bus.recv_errors"] += 1
            self._fail("recv", exc)
            return None
        if msg is not None and msg.is_error_frame and msg.arbitration_id & _CAN_ERR_BUSOFF:
            self.counters["bus.bus_off"] += 1
            self._fail("bus_off", "controller is bus-off")
        return msg

    def send(self, msg: can.Message) -> bool:
        bus = self.bus
        if bus is None:
            return False
        try:
            bus.send(msg, timeout=0.0)
        except (can.CanError, OSError, ValueError) as exc:
            self.counters["bus.send_errors"] += 1
            self._send_failures += 1
            now = self._clock.now_ns()
            self._limiter.log(logging.WARNING, "send", now, "send_failed", bus=self.name, error=exc)
            if self._send_failures >= SEND_FAILURES_BEFORE_REOPEN:
                self._fail("send", exc)
            return False
        self._send_failures = 0
        self.counters["bus.sent"] += 1
        return True

    def close(self) -> None:
        bus, self.bus = self.bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except (can.CanError, OSError, ValueError):  # closing a broken bus: nothing to do
                pass

    def _fail(self, cause: str, error: object) -> None:
        now = self._clock.now_ns()
        self.close()
        self._schedule_retry(now)
        _log.warning(
            kv(
                "bus_closed",
                bus=self.name,
                cause=cause,
                error=error,
                retry_s=self._backoff_ns / _NS,
            )
        )

    def _schedule_retry(self, now_ns: int) -> None:
        self._retry_at_ns = now_ns + self._backoff_ns
        self._backoff_ns = min(self._backoff_ns * 2, self._backoff_max_ns)


class ReceiveTime:
    """A received frame's time on the daemon's monotonic clock, from its receive timestamp.

    Under a receive backlog the loop reads frames long after they arrived; stamped when read,
    old frames would count as fresh. python-can's ``Message.timestamp`` is wall-clock seconds
    (SocketCAN: the kernel's receive time, SO_TIMESTAMP; the virtual bus: the send time), so
    the frame's age is ``wall_now - timestamp`` and its time ``mono_now - age``. A timestamp
    that is not finite, lies ahead of the wall clock by more than ``tolerance_s`` (a clock
    step) or is more than ``max_age_s`` old (an interface with a clock of its own) is not
    believed: the frame gets ``mono_now`` (counted as ``rx.timestamp_fallback``). The times
    never go backwards (the kernel stamps in receive order; reading two clocks per frame
    jitters by microseconds).
    """

    def __init__(
        self,
        wall_ns: Callable[[], int] = time.time_ns,
        *,
        max_age_s: float = 60.0,
        tolerance_s: float = 0.01,
    ) -> None:
        self._wall_ns = wall_ns
        self._max_age_s = max_age_s
        self._tolerance_s = tolerance_s
        self.fallbacks = 0
        self._last_ns: int | None = None

    def __call__(self, msg: can.Message, mono_now_ns: int) -> int:
        age_s = self._wall_ns() / _NS - msg.timestamp
        if not (-self._tolerance_s <= age_s <= self._max_age_s):  # NaN too
            self.fallbacks += 1
            t_ns = mono_now_ns
        else:
            t_ns = mono_now_ns - max(round(age_s * _NS), 0)
        if self._last_ns is not None and t_ns < self._last_ns:
            t_ns = min(self._last_ns, mono_now_ns)
        self._last_ns = t_ns
        return t_ns


TickHook = Callable[[ServiceCore, int], None]


class Daemon:
    """The real-time loop: ``run(stop)`` until the stop event is set.

    ``on_tick(scheduled_ns, started_ns)`` (optional) sees every tick, for benchmarks.
    ``receive_time`` (a :class:`ReceiveTime`) stamps each received frame with its receive
    timestamp on the clock; None (fake clocks, tests): with the clock's time when it is read.
    Hooks added with :meth:`add_tick_hook` run after each tick with ``(core, t_ns)`` and with
    :meth:`add_stop_hook` once at the end with ``(core, t_ns)`` (persistence, metrics); an
    exception from a hook is logged and does not stop the loop.
    """

    def __init__(
        self,
        core: ServiceCore,
        link: BusLink,
        clock: Clock,
        *,
        notifier: Notifier | None = None,
        on_tick: Callable[[int, int], None] | None = None,
        receive_time: ReceiveTime | None = None,
    ) -> None:
        self.core = core
        self.receive_time = receive_time
        self.link = link
        self.clock = clock
        self.notifier = notifier or Notifier({})
        self._on_tick = on_tick
        self._tick_hooks: list[TickHook] = []
        self._stop_hooks: list[TickHook] = []
        self._limiter = RateLimiter(_log)
        self._next_status_ns: int | None = None
        self.counters: dict[str, int] = {
            "loop.deadline_missed": 0,
            "loop.skipped_ticks": 0,
            "loop.lag_max_ns": 0,
            "loop.hook_errors": 0,
            "rx.timestamp_fallback": 0,
        }

    def add_tick_hook(self, hook: TickHook) -> None:
        self._tick_hooks.append(hook)

    def add_stop_hook(self, hook: TickHook) -> None:
        self._stop_hooks.append(hook)

    def all_counters(self) -> dict[str, int]:
        """The core's counters, the bus's and the loop's, by dotted name."""
        return {**self.core.counters(), **self.link.counters, **self.counters}

    def run(self, stop: threading.Event, until_ns: int | None = None) -> int:
        """Loop until ``stop`` is set (or the clock passes ``until_ns``); returns 0."""
        core, link, clock, notifier = self.core, self.link, self.clock, self.notifier
        period = core.period_ns
        next_ns = clock.now_ns()
        missed = False
        ready = False
        while not stop.is_set():
            now = clock.now_ns()
            if until_ns is not None and now >= until_ns:
                break
            if now >= next_ns:
                lag = now - next_ns
                if lag >= period:
                    # Whole periods lost: skip those deadlines, the next step covers the gap.
                    skipped = lag // period
                    self.counters["loop.skipped_ticks"] += skipped
                    if not missed:  # woke up late (an overrun was counted when it ended)
                        self.counters["loop.deadline_missed"] += 1
                    next_ns += skipped * period
                    lag = now - next_ns
                    missed = True
                frames = core.tick(next_ns, lag_ns=lag, deadline_missed=missed)
                missed = False
                if link.ensure(now):
                    for frame in frames:
                        link.send(frame)
                if self._on_tick is not None:
                    self._on_tick(next_ns, now)
                self._after_tick(next_ns, lag)
                next_ns += period
                done = clock.now_ns()
                if done > next_ns:
                    missed = True
                    self.counters["loop.deadline_missed"] += 1
                    self._limiter.log(
                        logging.WARNING,
                        "overrun",
                        done,
                        "deadline_missed",
                        late_ms=(done - next_ns) / 1e6,
                    )
                if not ready:
                    ready = True
                    notifier.ready(f"publishing on {link.name}")
                    _log.info(kv("ready", bus=link.name, period_ms=period / 1e6))
                notifier.watchdog(done)
                continue
            if not link.ensure(now):
                clock.idle_until(next_ns, stop)
                continue
            msg = link.recv(clock.recv_timeout_s(next_ns))
            if msg is None:
                clock.idle_until(next_ns, stop)
            elif self.receive_time is None:
                core.on_frame(msg, clock.now_ns())
            else:
                core.on_frame(msg, self.receive_time(msg, clock.now_ns()))
                self.counters["rx.timestamp_fallback"] = self.receive_time.fallbacks
        notifier.stopping()
        notifier.close()
        self._stop(clock.now_ns())
        return 0

    def _after_tick(self, t_ns: int, lag_ns: int) -> None:
        if lag_ns > self.counters["loop.lag_max_ns"]:
            self.counters["loop.lag_max_ns"] = lag_ns
        if lag_ns > LAG_WARN_NS:
            self._limiter.log(logging.WARNING, "lag", t_ns, "loop_lag", lag_ms=lag_ns / 1e6)
        for hook in self._tick_hooks:
            self._call(hook, t_ns)
        if self._next_status_ns is None:
            self._next_status_ns = t_ns + STATUS_PERIOD_NS
        elif t_ns >= self._next_status_ns:
            self._next_status_ns += STATUS_PERIOD_NS
            self._log_status()

    def _log_status(self) -> None:
        status = self.core.status()
        c = status.counters
        text = kv(
            "status",
            mode=status.mode.name,
            faults=f"0x{int(status.faults):04x}",
            rx_used=c["rx.used"],
            rx_rejected=c["rx.rejected"],
            tx=sum(c[f"tx.{name}"] for name in OUTPUT_MESSAGES),
            deadline_missed=self.counters["loop.deadline_missed"],
            lag_max_ms=self.counters["loop.lag_max_ns"] / 1e6,
        )
        _log.info(text)
        self.notifier.status(text)

    def _stop(self, t_ns: int) -> None:
        for hook in self._stop_hooks:
            self._call(hook, t_ns)
        self.link.close()
        nonzero = {k: v for k, v in self.all_counters().items() if v}
        _log.info(kv("stopped", mode=self.core.mode.name, **nonzero))
        _log.info(self.core.diagnostics_line())  # faults and modes: counts and durations

    def _call(self, hook: TickHook, t_ns: int) -> None:
        try:
            hook(self.core, t_ns)
        except Exception as exc:  # a hook must never take the loop down
            self.counters["loop.hook_errors"] += 1
            self._limiter.log(logging.ERROR, ("hook", id(hook)), t_ns, "hook_failed", error=exc)
