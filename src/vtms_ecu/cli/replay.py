"""`vtms-ecu replay LOG...`: recorded CAN logs through the service core, or onto a bus."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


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
    p.add_argument("--state-file", help="start from this stored model state")
    p.add_argument(
        "--out",
        help="results: .parquet, .csv (+ .meta.json beside it) or .mf4, one row per publish tick,"
        " with units and the absolute start time",
    )
    p.add_argument("--plot", help="write a plot of the results (PNG)")
    p.add_argument(
        "--tick-origin",
        choices=("auto", "first-frame"),
        default="auto",
        help="tick grid: 'auto' = the service's own first output frame in the log if any "
        "(reproduces a recorded live run), else the first input frame",
    )
    p.add_argument(
        "--max-gap",
        type=float,
        default=None,
        metavar="S",
        help="a pause of the inputs longer than this is a discontinuity: not ticked through, "
        "the model cooled down over it (engine off before it) or restarted (default 10 s)",
    )
    p.add_argument("--to-bus", action="store_true", help="send the frames onto a bus instead")
    add_player_arguments(p)
    p.set_defaults(run=run)


def add_player_arguments(p: argparse.ArgumentParser) -> None:
    """The options of --to-bus, named as python-can's can.player names them."""
    g = p.add_argument_group("onto a bus (--to-bus), as python-can's can.player")
    g.add_argument("-i", "--interface", default="socketcan", help="python-can interface")
    g.add_argument("-c", "--channel", default="vcan0", help="bus channel")
    g.add_argument("-b", "--bitrate", type=int, help="bit rate [bit/s]")
    g.add_argument("--fd", action="store_true", help="open the bus as CAN FD")
    g.add_argument("--data-bitrate", type=int, help="CAN FD data-phase bit rate [bit/s]")
    g.add_argument(
        "--bus-kwargs",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="more keyword arguments for can.Bus (e.g. app_name=CANalyzer serial=1234)",
    )
    g.add_argument("--speed", type=float, default=1.0, help="time factor (2: twice as fast)")
    g.add_argument("-g", "--gap", type=float, default=0.0, help="least time between frames [s]")
    g.add_argument("-s", "--skip", type=float, help="shorten pauses longer than this [s]")
    g.add_argument(
        "--ignore-timestamps",
        action="store_true",
        help="send frame after frame, --gap apart, whatever their times",
    )
    g.add_argument(
        "--loop", type=int, default=1, metavar="N", help="play the logs N times (0: until stopped)"
    )
    g.add_argument(
        "--log-channel",
        action="append",
        metavar="CH",
        help="only frames of this channel of the log (repeatable; e.g. 1 or can0)",
    )


def run(args: argparse.Namespace) -> int:
    from vtms_ecu.recordings.logformats import log_format

    for path in args.logs:  # an unknown format or a missing extra before anything else
        log_format(path).require(f"vtms-ecu replay {path}")
    if args.to_bus:
        return _to_bus(args)
    if not args.out and not args.plot:
        print("error: give --out (and/or --plot), or --to-bus", file=sys.stderr)
        return 2
    from vtms_ecu.extras import require

    require("offline", "vtms-ecu replay --out/--plot")
    if args.out:
        from vtms_ecu.replay.results import result_format

        result_format(args.out).require(f"vtms-ecu replay --out {args.out}")
    from tqdm import tqdm

    from vtms_ecu.config import load_config
    from vtms_ecu.replay import replay
    from vtms_ecu.replay.report import plot_result, summary_lines, write_table
    from vtms_ecu.service.core import ServiceCore

    if args.max_gap is not None and not args.max_gap > 0:  # NaN too
        print(
            f"error: --max-gap {args.max_gap} is not a positive number of seconds", file=sys.stderr
        )
        return 2
    cli = {"vehicle": args.vehicle, "dbc": args.dbc, "state_file": args.state_file}
    config = load_config(args.config, cli=cli)
    core = ServiceCore.from_config(config)
    if config.state_file is not None:
        _restore(core, config.state_file)
    with tqdm(unit=" s of log", disable=None, leave=False, file=sys.stderr) as bar:

        def progress(done_s: float) -> None:
            bar.update(done_s - bar.n)

        gap = {} if args.max_gap is None else {"max_gap_s": args.max_gap}
        result = replay(args.logs, core, origin=args.tick_origin, progress=progress, **gap)
    if args.out:
        write_table(result, args.out, core.db)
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


def _bus_kwargs(items: list[str]) -> dict[str, object]:
    """``KEY=VALUE`` -> {KEY: VALUE}, VALUE as int, float, bool or string."""
    from vtms_ecu.errors import ConfigError

    out: dict[str, object] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--bus-kwargs: {item!r} is not KEY=VALUE")
        value: object = text
        for parse in (int, float):
            try:
                value = parse(text)
                break
            except ValueError:
                pass
        if text.lower() in ("true", "false"):
            value = text.lower() == "true"
        out[key] = value
    return out


def _to_bus(args: argparse.Namespace) -> int:
    import itertools

    import can

    from vtms_ecu.errors import ConfigError, DataError
    from vtms_ecu.recordings.logformats import read_frames
    from vtms_ecu.replay.pacing import PlayOptions, play
    from vtms_ecu.service.clock import MonotonicClock

    if args.loop < 0:
        raise ConfigError(f"--loop: {args.loop} is negative (0: until stopped)")
    try:
        options = PlayOptions(
            speed=args.speed,
            gap_s=args.gap,
            skip_s=args.skip,
            ignore_timestamps=args.ignore_timestamps,
        )
    except ValueError as exc:
        raise ConfigError(f"replay --to-bus: {exc}") from exc
    kwargs = _bus_kwargs(args.bus_kwargs)
    if args.bitrate is not None:
        kwargs["bitrate"] = args.bitrate
    if args.data_bitrate is not None:
        kwargs["data_bitrate"] = args.data_bitrate
    if args.fd:
        kwargs["fd"] = True
    passes = itertools.count() if args.loop == 0 else range(args.loop)
    channels = None if not args.log_channel else {str(c) for c in args.log_channel}

    def frames():  # type: ignore[no-untyped-def]
        for _ in passes:
            for frame in read_frames(args.logs):
                if channels is None or str(frame.channel) in channels:
                    yield frame

    for path in args.logs:  # missing files before the bus opens
        if not Path(path).is_file():
            raise DataError(f"{path}: no such log file")
    try:
        bus = can.Bus(interface=args.interface, channel=args.channel, **kwargs)
    except (can.CanError, OSError, ValueError, TypeError, ImportError) as exc:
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
        stats = play(frames(), send, MonotonicClock(), options=options)
    except KeyboardInterrupt:
        return 130
    finally:
        bus.shutdown()
    print(
        f"sent {stats.frames} frames ({stats.send_errors} send errors) in {stats.passes} "
        f"pass(es) over {stats.wall_span_ns / 1e9:.3f} s for {stats.log_span_ns / 1e9:.3f} s "
        f"of log at speed {args.speed:g} (drift {stats.drift * 100:+.3f} %, worst lateness "
        f"{stats.max_late_ns / 1e6:.2f} ms)"
    )
    return 0
