"""`vtms-ecu replay LOG...`: recorded CAN logs through the service core, or onto a bus."""

from __future__ import annotations

import argparse
import sys


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    from vtms_ecu.recordings.logformats import LOG_FORMATS

    p = sub.add_parser(
        "replay",
        help="replay CAN logs through the service (results table) or onto a bus (--to-bus)",
        description="Feeds the frames of the logs (in sequence) through the same service core "
        "as the daemon, clock driven by the frame timestamps, as fast as possible. Formats by "
        "suffix: " + ", ".join(sorted(LOG_FORMATS)) + " (optionally .gz).",
    )
    p.add_argument("logs", nargs="+", metavar="LOG")
    p.add_argument("--config", help="service configuration TOML (dbc, vehicle, dt_s)")
    p.add_argument("--vehicle", help="vehicle file (overrides the configuration)")
    p.add_argument("--dbc", help="DBC file (overrides the configuration)")
    p.add_argument(
        "--inputs",
        help="input map the logs are decoded with (TOML file or packaged map: vtms_ecu, j1939,"
        " obd2; overrides the configuration)",
    )
    p.add_argument("--state-file", help="start from this stored model state")
    p.add_argument("--out", help="results table: .parquet or .csv (one row per publish tick)")
    p.add_argument("--plot", help="write a plot of the results (PNG)")
    p.add_argument(
        "--tick-origin",
        choices=("auto", "first-frame"),
        default="auto",
        help="tick grid: 'auto' = the service's own first output frame in the log if any "
        "(reproduces a recorded live run), else the first input frame",
    )
    p.add_argument("--to-bus", action="store_true", help="send the frames onto a bus instead")
    p.add_argument("--interface", default="socketcan", help="python-can interface (--to-bus)")
    p.add_argument("--channel", default="vcan0", help="bus channel (--to-bus)")
    p.add_argument("--speed", type=float, default=1.0, help="time factor for --to-bus")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    if args.to_bus:
        return _to_bus(args)
    if not args.out and not args.plot:
        print("error: give --out (and/or --plot), or --to-bus", file=sys.stderr)
        return 2
    from tqdm import tqdm

    from vtms_ecu.config import load_config
    from vtms_ecu.replay import replay
    from vtms_ecu.replay.report import plot_result, summary_lines, write_table
    from vtms_ecu.service.core import ServiceCore

    cli = {
        "vehicle": args.vehicle,
        "dbc": args.dbc,
        "inputs": args.inputs,
        "state_file": args.state_file,
    }
    config = load_config(args.config, cli=cli)
    core = ServiceCore.from_config(config)
    if config.state_file is not None:
        _restore(core, config.state_file)
    with tqdm(unit=" s of log", disable=None, leave=False, file=sys.stderr) as bar:

        def progress(done_s: float) -> None:
            bar.update(done_s - bar.n)

        result = replay(args.logs, core, origin=args.tick_origin, progress=progress)
    if args.out:
        write_table(result, args.out)
    if args.plot:
        plot_result(result, args.plot, title=", ".join(args.logs))
    for line in result.read.problems[:10]:
        print(f"warning: {line}", file=sys.stderr)
    for line in summary_lines(result):
        print(line)
    timing = result.timing_s
    print(
        f"replayed in {timing['total_s']:.2f} s ({timing['cpu_s']:.2f} s CPU): "
        f"{result.duration_s / max(timing['total_s'], 1e-9):.0f}x real time "
        f"({result.duration_s / max(timing['cpu_s'], 1e-9):.0f}x on CPU time)"
        + (f"; results in {args.out}" if args.out else "")
    )
    return 0


def _restore(core: object, path: object) -> None:
    from vtms_ecu.replay.state import restore_from_file

    restore_from_file(core, path)  # type: ignore[arg-type]


def _to_bus(args: argparse.Namespace) -> int:
    import can

    from vtms_ecu.errors import ConfigError
    from vtms_ecu.recordings.logformats import read_frames
    from vtms_ecu.replay import play
    from vtms_ecu.service.clock import MonotonicClock

    try:
        bus = can.Bus(interface=args.interface, channel=args.channel)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise ConfigError(f"cannot open bus {args.interface}:{args.channel} ({exc})") from exc

    def send(frame):  # type: ignore[no-untyped-def]
        bus.send(
            can.Message(
                arbitration_id=frame.arbitration_id,
                is_extended_id=frame.is_extended,
                data=frame.data,
                is_fd=len(frame.data) > 8,
            )
        )

    try:
        stats = play(read_frames(args.logs), send, MonotonicClock(), args.speed)
    except KeyboardInterrupt:
        return 130
    finally:
        bus.shutdown()
    print(
        f"sent {stats.frames} frames ({stats.send_errors} send errors) over "
        f"{stats.wall_span_ns / 1e9:.3f} s for {stats.log_span_ns / 1e9:.3f} s of log at speed "
        f"{args.speed:g} (drift {stats.drift * 100:+.3f} %, worst lateness "
        f"{stats.max_late_ns / 1e6:.2f} ms)"
    )
    return 0
