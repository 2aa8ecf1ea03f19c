"""`vtms-ecu simulate`: the thermal model on a drive cycle, without CAN."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vtms_ecu.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("simulate", help="run the thermal model on a drive cycle (no CAN)")
    p.add_argument("--cycle", default="nedc", help="nedc | wltc | constant:KMH:SECONDS | FILE.csv")
    p.add_argument("--ambient", type=float, default=20.0, help="ambient temperature [degC]")
    p.add_argument(
        "--initial-temp",
        type=float,
        help="initial temperature of every node [degC] (default ambient)",
    )
    p.add_argument("--dt", type=float, help="model step [s] (default: the vehicle file's)")
    p.add_argument("--vehicle", help="vehicle file (default: the packaged reference vehicle)")
    p.add_argument(
        "--engine-off",
        choices=("vehicle", "on", "off"),
        default="vehicle",
        help="hybrid engine-off phases: as the vehicle file says, forced on, or off",
    )
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.set_defaults(run=run, requires=("offline",))


def run(args: argparse.Namespace) -> int:
    from vtms_ecu.offline import ZERO_DEGC_K, run_cycle, write_outputs
    from vtms_ecu.vehicle import load_vehicle

    if args.dt is not None and not 0.001 <= args.dt <= 10.0:
        raise ConfigError(f"--dt: {args.dt} outside [0.001, 10] s")
    if not -50.0 <= args.ambient <= 60.0:
        raise ConfigError(f"--ambient: {args.ambient} outside [-50, 60] degC")
    vehicle = load_vehicle(args.vehicle)
    engine_off = {"vehicle": None, "on": True, "off": False}[args.engine_off]
    initial = args.initial_temp + ZERO_DEGC_K if args.initial_temp is not None else None
    trace, result = run_cycle(
        vehicle, args.cycle, args.ambient + ZERO_DEGC_K, args.dt, initial, engine_off
    )
    meta = {
        "vehicle": vehicle.id,
        "cycle": args.cycle,
        "ambient_degC": args.ambient,
        "title": f"{vehicle.id}: {args.cycle} at {args.ambient:g} °C",
    }
    summary = write_outputs(args.out, trace, result, meta)
    summary.pop("title", None)
    print(json.dumps(summary, indent=2))
    print(
        f"wrote {args.out / 'timeseries.csv'}, {args.out / 'plot.png'}, {args.out / 'summary.json'}"
    )
    return 0
