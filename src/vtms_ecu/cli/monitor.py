"""`vtms-ecu monitor`: a live view of the service's outputs on a bus, decoded with the DBC."""

from __future__ import annotations

import argparse
import logging
import sys
import threading
import time
from pathlib import Path

from vtms_ecu.cli.run import add_bus_arguments, install_stop_handlers
from vtms_ecu.errors import ConfigError

_NS = 1_000_000_000
#: Live view: redraw this often [s].
REDRAW_S = 0.2
#: After a receive error, wait this long before the next try [s].
RETRY_S = 0.5

log = logging.getLogger("vtms_ecu.monitor")


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "monitor",
        help="live view of the service's outputs on a bus, decoded with the DBC",
        description="Listens on a bus carrying the service's outputs (the running daemon, a "
        "replay onto the bus) and shows the virtual temperatures with their qualifiers and "
        "sigma, ServiceMode, FaultFlags by name, sparklines of the last minutes, frame rates "
        "and frames rejected by the E2E check. Plain lines when stdout is not a terminal. "
        "Bus settings as for run: defaults < --config FILE < VTMS_* environment < options.",
    )
    add_bus_arguments(p)
    p.add_argument("--config", type=Path, help="TOML configuration file (bus and DBC)")
    p.add_argument("--dbc", help="DBC file (default: the packaged contract)")
    p.add_argument(
        "--history", type=float, default=5.0, metavar="MIN", help="sparkline span [min] (5)"
    )
    p.add_argument(
        "--interval", type=float, default=1.0, metavar="S", help="plain lines: one every S s (1)"
    )
    p.add_argument("--plain", action="store_true", help="plain lines even on a terminal")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from vtms_ecu.service.lean import import_can_lean

    import_can_lean()
    import can

    from vtms_ecu.canio.dbc import load_database
    from vtms_ecu.config import load_config
    from vtms_ecu.monitor import LiveScreen, OutputMonitor, PlainLines, plain_line, screen
    from vtms_ecu.service.daemon import BusSpec, open_bus

    if not args.history > 0:
        raise ConfigError(f"--history: {args.history:g} is not a positive number of minutes")
    if not args.interval > 0:
        raise ConfigError(f"--interval: {args.interval:g} is not a positive number of seconds")
    cli = {
        "interface": args.interface,
        "channel": args.channel,
        "fd": args.fd,
        "bitrate": args.bitrate,
        "dbc": args.dbc,
    }
    config = load_config(args.config, cli=cli)
    monitor = OutputMonitor(load_database(config.dbc), history_s=args.history * 60)
    filters = [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in monitor.receive_ids]
    spec = BusSpec.from_config(config, filters)
    try:
        bus = open_bus(spec)
    except (can.CanError, OSError, ValueError) as exc:
        raise ConfigError(f"cannot open bus {spec.describe()} ({exc})") from exc
    stop = threading.Event()
    install_stop_handlers(stop)
    title = f"vtms-ecu monitor  {spec.describe()}"
    live = sys.stdout.isatty() and not args.plain
    period_ns = round((REDRAW_S if live else args.interval) * _NS)
    start_ns = time.monotonic_ns()
    end_ns = None if args.duration is None else start_ns + round(args.duration * _NS)
    try:
        if live:
            with LiveScreen() as view:

                def show(now_ns: int) -> None:
                    width, height = view.size()
                    snap = monitor.snapshot(now_ns)
                    view.draw(screen(snap, width, height, title, log_lines=view.log_lines()))

                _loop(bus, monitor, stop, period_ns, end_ns, show)
        else:
            out = PlainLines()

            def line(now_ns: int) -> None:
                snap = monitor.snapshot(now_ns)
                out.line(plain_line(snap, f"t={(now_ns - start_ns) / _NS:.1f}s"))

            _loop(bus, monitor, stop, period_ns, end_ns, line)
    finally:
        bus.shutdown()
    return 0


def _loop(bus, monitor, stop, period_ns, end_ns, show) -> None:  # type: ignore[no-untyped-def]
    """Receive until ``stop`` (or ``end_ns``), calling ``show(now_ns)`` every ``period_ns`` on
    absolute deadlines."""
    import can

    next_ns = time.monotonic_ns()
    while not stop.is_set():
        now = time.monotonic_ns()
        if end_ns is not None and now >= end_ns:
            break
        if now >= next_ns:
            show(now)
            next_ns += period_ns
            if next_ns <= now:  # a slow frame: no catch-up burst
                next_ns = now + period_ns
            continue
        try:
            msg = bus.recv(timeout=(next_ns - now) / _NS)
        except (can.CanError, OSError) as exc:
            log.warning("receive failed: %s", exc)
            stop.wait(RETRY_S)
            continue
        if msg is not None and not msg.is_error_frame and not msg.is_remote_frame:
            monitor.feed(msg.arbitration_id, msg.data, time.monotonic_ns(), msg.is_extended_id)
    show(time.monotonic_ns())
