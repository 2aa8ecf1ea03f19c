"""`vtms-ecu demo`: a vehicle and the daemon on a virtual bus, time-accelerated, with a view."""

from __future__ import annotations

import argparse
import math
import sys
import threading

from vtms_ecu.errors import ConfigError

#: Plain (non-TTY) output: one line per this many simulated seconds.
_PLAIN_EVERY_S = 60.0
#: Live view: redraw about ten times per wall-clock second.
_LIVE_REDRAWS_PER_S = 10.0
#: Sparklines: the last 20 simulated minutes, one sample per 5 s.
_HISTORY_S = 1200.0
_HISTORY_PERIOD_S = 5.0


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "demo",
        help="the whole service in one process: a simulated vehicle, the daemon, a live view",
        description="A simulated vehicle drives a cycle (cold NEDC by default) and sends its "
        "frames on a python-can virtual bus; the daemon runs exactly as in production on a "
        "simulated clock, time-accelerated; the view shows what it publishes.",
    )
    p.add_argument("--cycle", default="nedc", help="nedc | wltc | constant:KMH:SECONDS | FILE.csv")
    p.add_argument(
        "--speed",
        type=float,
        default=60.0,
        help="time acceleration (default 60: a NEDC in 20 s); 0 runs as fast as possible",
    )
    p.add_argument("--ambient", type=float, default=20.0, help="ambient temperature [degC]")
    p.add_argument("--duration", type=float, help="simulated seconds (default: the cycle)")
    p.add_argument("--vehicle", help="vehicle file (default: the packaged reference vehicle)")
    p.add_argument("--plain", action="store_true", help="plain periodic lines even on a terminal")
    p.set_defaults(run=run)


def _vehicle_line(view) -> str:  # type: ignore[no-untyped-def]
    engine = f"{view.engine_speed_rpm:5.0f} rpm" if view.engine_running else "  off    "
    return (
        f"vehicle {view.vehicle_speed_kmh:6.1f} km/h   engine {engine}   coolant measured "
        f"{view.coolant_measured_degC:6.1f} degC"
    )


def _plain_prefix(view) -> str:  # type: ignore[no-untyped-def]
    return (
        f"t={view.t_s:6.0f}s v={view.vehicle_speed_kmh:5.1f}km/h "
        f"coolant_measured={view.coolant_measured_degC:5.1f}degC"
    )


def _print_summary(s) -> None:
    print()
    print(f"demo finished: {s.cycle}, {s.simulated_s:.0f} s simulated in {s.wall_s:.1f} s "
          f"(x{s.acceleration:.0f})")  # fmt: skip
    print(
        f"  frames: {s.frames_in} inputs received, {s.frames_rejected} rejected, "
        f"{s.frames_out} outputs published; deadline misses {s.deadline_misses}"
    )
    share = ", ".join(f"{k} {v:.0%}" for k, v in s.mode_share.items() if v > 0)
    print(f"  modes: {share}")
    names = (
        ("CoolantTempEngineOutModel", "coolant engine out (model)"),
        ("StagnantCoolantTemp", "stagnant coolant (head jacket)"),
        ("ValveBridgeTemp", "valve bridge"),
        ("OilTempModel", "oil"),
    )
    for key, label in names:
        if key in s.final_degC:
            print(
                f"  {label:32s} end {s.final_degC[key]:6.1f} °C   peak {s.peak_degC[key]:6.1f} °C"
            )
    if not math.isnan(s.coolant_measured_end_degC):
        print(
            f"  coolant engine out (measured)    end {s.coolant_measured_end_degC:6.1f} °C   "
            f"model vs measured max {s.coolant_model_error_max_K:.2f} K"
        )


def run(args: argparse.Namespace) -> int:
    from vtms_ecu.service.lean import import_can_lean

    import_can_lean()
    from vtms_ecu.canio.dbc import load_database
    from vtms_ecu.canio.units import degc_to_K
    from vtms_ecu.cli.run import install_stop_handlers
    from vtms_ecu.service.demo import run_demo
    from vtms_ecu.vehicle import load_vehicle

    if not 0.0 <= args.speed <= 100_000.0:
        raise ConfigError(f"--speed: {args.speed:g} outside [0, 100000] (0: as fast as possible)")
    if not -50.0 <= args.ambient <= 60.0:
        raise ConfigError(f"--ambient: {args.ambient:g} outside [-50, 60] degC")
    if args.duration is not None and not args.duration > 0:
        raise ConfigError(f"--duration: {args.duration:g} is not a positive number of seconds")
    from vtms_ecu.monitor import LiveScreen, OutputMonitor, plain_line, screen

    db = load_database()
    # The demo shows what the monitor shows (the same view of the bus, on simulated time).
    monitor = OutputMonitor(db, history_s=_HISTORY_S, history_period_s=_HISTORY_PERIOD_S)
    live = sys.stdout.isatty() and not args.plain
    stop = threading.Event()
    install_stop_handlers(stop)
    options = {
        "cycle": args.cycle,
        "ambient_K": degc_to_K(args.ambient),
        "speed": args.speed,
        "duration_s": args.duration,
        "stop": stop,
        "on_output": monitor.feed,
    }
    if live:
        view_every = max(args.speed, 1.0) / _LIVE_REDRAWS_PER_S if args.speed > 0 else 10.0
        title = f"vtms-ecu demo  {args.cycle}  (x{args.speed:g})"
        with LiveScreen() as screen_:

            def on_view(view) -> None:  # type: ignore[no-untyped-def]
                width, height = screen_.size()
                header = [f"t = {view.t_s:6.0f} s   " + _vehicle_line(view)]
                snap = monitor.snapshot(round(view.t_s * 1e9))
                lines = screen(snap, width, height, title, header, screen_.log_lines())
                screen_.draw(lines)

            summary = run_demo(
                db,
                load_vehicle(args.vehicle),
                view_every_s=view_every,
                on_view=on_view,
                **options,  # type: ignore[arg-type]
            )
    else:

        def on_plain(view) -> None:  # type: ignore[no-untyped-def]
            snap = monitor.snapshot(round(view.t_s * 1e9))
            print(plain_line(snap, _plain_prefix(view)), flush=True)

        summary = run_demo(
            db,
            load_vehicle(args.vehicle),
            view_every_s=_PLAIN_EVERY_S,
            on_view=on_plain,
            **options,  # type: ignore[arg-type]
        )
    _print_summary(summary)
    return 0
