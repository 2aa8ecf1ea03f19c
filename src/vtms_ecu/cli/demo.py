"""`vtms-ecu demo`: a vehicle and the daemon on a virtual bus, time-accelerated, with a view."""

from __future__ import annotations

import argparse
import math
import sys
import threading

from vtms_ecu.errors import ConfigError

_QUALIFIER = {0: "valid", 1: "degraded", 2: "substitute", 3: "n/a"}
_MODE = {0: "Init", 1: "Normal", 2: "Degraded", 3: "Fallback"}
#: Plain (non-TTY) output: one line per this many simulated seconds.
_PLAIN_EVERY_S = 60.0
#: Live view: redraw about ten times per wall-clock second.
_LIVE_REDRAWS_PER_S = 10.0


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


def _status_text(status: dict[str, int]) -> tuple[str, str, str, str]:
    mode = _MODE.get(status.get("ServiceMode", 0), "?")
    q = tuple(
        _QUALIFIER.get(status.get(name, 3), "?")
        for name in (
            "StagnantCoolantTempQual",
            "ValveBridgeTempQual",
            "CoolantTempEngineOutModelQual",
        )
    )
    return mode, q[0], q[1], q[2]


def _faults(status: dict[str, int]) -> str:
    from vtms_ecu.canio.faults import FaultFlag

    flags = FaultFlag(status.get("FaultFlags", 0))
    return ",".join(f.name.lower() for f in FaultFlag if f & flags) or "none"


def _live_lines(view, cycle: str, speed: float) -> list[str]:
    mode, q_stag, q_vb, q_out = _status_text(view.status)
    t = view.temps_degC
    engine = f"{view.engine_speed_rpm:5.0f} rpm" if view.engine_running else "  off    "
    return [
        f"vtms-ecu demo  {cycle}  t = {view.t_s:6.0f} s  (x{speed:g})   mode {mode:<8s}",
        f"  vehicle {view.vehicle_speed_kmh:6.1f} km/h   engine {engine}",
        f"  coolant engine out   measured {view.coolant_measured_degC:6.1f} °C"
        f"   model {t['CoolantTempEngineOutModel']:6.1f} °C  {q_out}",
        f"  stagnant coolant (head jacket)     {t['StagnantCoolantTemp']:6.1f} °C  {q_stag}",
        f"  valve bridge                       {t['ValveBridgeTemp']:6.1f} °C  {q_vb}",
        f"  oil                                {t['OilTempModel']:6.1f} °C",
        f"  faults {_faults(view.status):<40s} frames in {view.frames_rx}  out {view.frames_tx}",
    ]


def _plain_line(view) -> str:
    mode, q_stag, q_vb, q_out = _status_text(view.status)
    t = view.temps_degC
    return (
        f"t={view.t_s:6.0f}s v={view.vehicle_speed_kmh:5.1f}km/h "
        f"coolant={view.coolant_measured_degC:5.1f} model={t['CoolantTempEngineOutModel']:5.1f} "
        f"stagnant={t['StagnantCoolantTemp']:5.1f} valve_bridge={t['ValveBridgeTemp']:5.1f} "
        f"oil={t['OilTempModel']:5.1f} degC mode={mode} qual={q_stag}/{q_vb}/{q_out}"
    )


class _LiveView:
    def __init__(self, cycle: str, speed: float) -> None:
        self.cycle, self.speed = cycle, speed
        self.height = 0

    def __call__(self, view) -> None:
        lines = _live_lines(view, self.cycle, self.speed)
        out = sys.stdout
        if self.height:
            out.write(f"\x1b[{self.height}F")
        for line in lines:
            out.write("\x1b[2K" + line + "\n")
        out.flush()
        self.height = len(lines)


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
    live = sys.stdout.isatty() and not args.plain
    if live:
        view_every = max(args.speed, 1.0) / _LIVE_REDRAWS_PER_S if args.speed > 0 else 10.0
        on_view = _LiveView(args.cycle, args.speed)
    else:
        view_every = _PLAIN_EVERY_S
        on_view = lambda v: print(_plain_line(v), flush=True)  # noqa: E731
    stop = threading.Event()
    install_stop_handlers(stop)
    summary = run_demo(
        load_database(),
        load_vehicle(args.vehicle),
        cycle=args.cycle,
        ambient_K=degc_to_K(args.ambient),
        speed=args.speed,
        duration_s=args.duration,
        view_every_s=view_every,
        on_view=on_view,
        stop=stop,
    )
    _print_summary(summary)
    return 0
