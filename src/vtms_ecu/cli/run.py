"""`vtms-ecu run`: the live daemon on a CAN bus (SocketCAN vcan0 by default)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path

from vtms_ecu.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "run",
        help="run the daemon: inputs from CAN, virtual temperatures to CAN",
        description="Run the virtual temperature sensors on a CAN bus until SIGTERM/SIGINT. "
        "Settings: defaults < --config FILE < VTMS_* environment < these options.",
    )
    add_bus_arguments(p)
    p.add_argument("--config", type=Path, help="TOML configuration file")
    p.add_argument("--dbc", help="DBC file (default: the packaged contract)")
    p.add_argument("--vehicle", help="vehicle file (default: the packaged reference vehicle)")
    p.add_argument("--dt", dest="dt_s", type=float, help="model step [s] (default: vehicle's)")
    p.add_argument(
        "--log-level",
        dest="service_log_level",
        choices=("debug", "info", "warning", "error"),
        help="log level of the daemon (default: the global --log-level, else log_level of the "
        "configuration, else info)",
    )
    p.add_argument("--state-file", type=Path, help="stored model state for warm starts")
    p.add_argument("--save-period", dest="save_period_s", type=float, help="[s] (default 10)")
    p.add_argument(
        "--duration", type=float, help="stop after this many seconds (default: run until stopped)"
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        metavar="N",
        help="run the loop under SCHED_FIFO priority N (1-99; needs CAP_SYS_NICE; default off)",
    )
    p.set_defaults(run=run)


def add_bus_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--interface", help="python-can interface (default: socketcan)")
    p.add_argument("--channel", help="bus channel (default: vcan0)")
    p.add_argument(
        "--fd", action=argparse.BooleanOptionalAction, default=None, help="open the bus as CAN FD"
    )
    p.add_argument("--bitrate", type=int, help="bit rate [bit/s] for interfaces that set it")


def install_stop_handlers(stop: threading.Event) -> None:
    """SIGTERM and SIGINT set ``stop``: the loop ends cleanly within one period."""

    def handler(signum: int, frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def run(args: argparse.Namespace) -> int:
    from vtms_ecu.service.lean import import_can_lean

    import_can_lean()
    from vtms_ecu.config import load_config
    from vtms_ecu.service.clock import MonotonicClock
    from vtms_ecu.service.core import ServiceCore
    from vtms_ecu.service.daemon import (
        BusLink,
        BusSpec,
        Daemon,
        ReceiveTime,
        open_bus,
        set_realtime_priority,
    )
    from vtms_ecu.service.logfmt import kv
    from vtms_ecu.service.notify import Notifier

    cli = {
        "interface": args.interface,
        "channel": args.channel,
        "fd": args.fd,
        "bitrate": args.bitrate,
        "dbc": args.dbc,
        "vehicle": args.vehicle,
        "dt_s": args.dt_s,
        # `vtms-ecu --log-level X run` and `vtms-ecu run --log-level X` are both the command line
        "log_level": args.service_log_level or args.log_level,
        "state_file": args.state_file,
        "save_period_s": args.save_period_s,
    }
    config = load_config(args.config, cli=cli)
    logging.getLogger().setLevel(config.log_level.upper())
    if config.metrics:  # before the bus opens: a missing extra is a start-up error
        from vtms_ecu.extras import require

        require("metrics", "vtms-ecu run with metrics = true")
    stop = threading.Event()
    install_stop_handlers(stop)
    core = ServiceCore.from_config(config)
    spec = BusSpec.from_config(config, core.can_filters())
    clock = MonotonicClock()
    link = BusLink(lambda: open_bus(spec), clock, name=spec.describe())
    link.open()
    if not 0 <= args.rt_priority <= 99:
        raise ConfigError(f"--rt-priority: {args.rt_priority} outside [0, 99]")
    set_realtime_priority(args.rt_priority)
    daemon = Daemon(core, link, clock, notifier=Notifier(), receive_time=ReceiveTime())
    from vtms_ecu.service.persist import attach

    attach(daemon, config)  # warm start and periodic saves when state_file is configured
    if config.metrics:  # imported only when on: otherwise no prometheus_client, no socket
        from vtms_ecu.service.metrics import attach_metrics

        attach_metrics(daemon, config.metrics_port, config.metrics_address)
    until = None
    if args.duration is not None:
        until = clock.now_ns() + round(args.duration * 1e9)
    logging.getLogger("vtms_ecu.service").info(
        kv("starting", bus=spec.describe(), vehicle=core.vehicle.id, dt_s=core.dt_s)
    )
    code = daemon.run(stop, until_ns=until)
    sys.stdout.flush()
    return code
