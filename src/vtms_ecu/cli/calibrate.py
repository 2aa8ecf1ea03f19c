"""`vtms-ecu calibrate`: fit the model to recordings, find what it misses, write a report."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from vtms_ecu.errors import ConfigError, DataError


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "calibrate", help="calibrate the model on recordings and search the effect library"
    )
    p.add_argument("data", nargs="+", type=Path, help="recordings to calibrate on")
    p.add_argument("--validate", nargs="+", type=Path, default=[], help="validation recordings")
    p.add_argument("--vehicle", required=True, type=Path, help="vehicle file to start from")
    p.add_argument("--out", required=True, type=Path, help="output directory")
    p.add_argument(
        "--channels",
        nargs="+",
        default=None,
        help="measured channels to fit (default: every one the data have)",
    )
    p.add_argument(
        "--channel-map",
        nargs="+",
        default=[],
        metavar="COLUMN=NODE",
        help="compare a further measured column (degC) with a model node, e.g."
        " liner_tc_degC=block_liner",
    )
    p.add_argument(
        "--sensor-lag",
        nargs="+",
        default=[],
        metavar="CHANNEL=S",
        help="first-order lag of a channel's sensor [s] (default: by the channel's kind)",
    )
    p.add_argument(
        "--sensor-noise",
        nargs="+",
        default=[],
        metavar="CHANNEL=K",
        help="1-sigma noise of a channel [K] (default: estimated from the data)",
    )
    p.add_argument("--preset", default=None, help="import preset of the recordings (default: auto)")
    p.add_argument(
        "--inputs",
        help="input map for recordings that are CAN logs (a TOML file or a packaged map's name;"
        " default: the service's contract)",
    )
    p.add_argument("--dt", type=float, default=2.0, help="model step of the fits [s]")
    p.add_argument(
        "--holdout",
        type=float,
        default=0.3,
        help="without --validate: share of each recording held out (its end)",
    )
    p.add_argument("--effects", nargs="*", default=None, help="candidate effects (default: all)")
    p.add_argument("--rounds", type=int, default=3, help="rounds of the effect loop")
    p.add_argument("--quick", action="store_true", help="fewer optimiser steps (a smoke run)")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes for the model runs (default: $VTMS_CALIBRATION_WORKERS, else every"
        " core; 1: this process only)",
    )
    p.set_defaults(run=run, requires=("offline",))


def run(args: argparse.Namespace) -> int:
    from vtms_ecu.calibration.channels import parse_channel_map, parse_channel_values
    from vtms_ecu.calibration.data import CHANNELS
    from vtms_ecu.calibration.pipeline import calibrate_files
    from vtms_ecu.model.effects import EFFECTS

    if not 0.1 <= args.dt <= 10.0:
        raise ConfigError(f"--dt: {args.dt} outside [0.1, 10] s")
    channel_map = parse_channel_map(args.channel_map)
    known = {**CHANNELS, **channel_map}
    if args.channels:
        bad = [c for c in args.channels if c not in known]
        if bad:
            raise ConfigError(f"--channels: unknown {', '.join(bad)} (known: {', '.join(known)})")
    lags = parse_channel_values(args.sensor_lag, "--sensor-lag", 0.0, 600.0)
    noises = parse_channel_values(args.sensor_noise, "--sensor-noise", 0.001, 50.0)
    for option, given in (("--sensor-lag", lags), ("--sensor-noise", noises)):
        bad = [c for c in given if c not in known]
        if bad:
            raise ConfigError(f"{option}: unknown channel {', '.join(bad)}")
    if args.effects:
        bad = [e for e in args.effects if e not in EFFECTS]
        if bad:
            raise ConfigError(f"--effects: unknown {', '.join(bad)} (known: {', '.join(EFFECTS)})")
    if not args.validate and not 0.05 <= args.holdout <= 0.7:
        raise DataError(f"--holdout: {args.holdout} outside [0.05, 0.7]")
    if args.workers is not None and not 1 <= args.workers <= 256:
        raise ConfigError(f"--workers: {args.workers} outside [1, 256]")

    from tqdm import tqdm

    bars: list[tqdm] = []  # type: ignore[type-arg]

    def progress(msg: str) -> None:
        if not bars:  # created at the first step: errors before it print alone
            bars.append(tqdm(desc="calibrate", unit="step", leave=False))
        bars[0].update(1)
        bars[0].set_postfix_str(msg[:60])

    from vtms_ecu.calibration import parallel

    env_before = os.environ.get(parallel.ENV)
    if args.workers is not None:
        os.environ[parallel.ENV] = str(args.workers)
    try:
        rep = calibrate_files(
            args.data,
            args.validate,
            args.vehicle,
            args.out,
            channels=args.channels,
            preset=args.preset,
            dt_s=args.dt,
            holdout=args.holdout,
            effects=args.effects,
            rounds=args.rounds,
            quick=args.quick,
            progress=progress,
            inputs=args.inputs,
            channel_map=channel_map,
            sensor_lag_s=lags,
            sensor_noise_K=noises,
        )
    finally:
        for bar in bars:
            bar.close()
        parallel.shutdown()
        if env_before is None:
            os.environ.pop(parallel.ENV, None)
        else:
            os.environ[parallel.ENV] = env_before
    for role in ("calibration", "validation"):
        for ch, m in rep["final"]["metrics"].get(role, {}).items():
            b = rep["baseline"]["metrics"][role][ch]
            print(
                f"{role:11s} {ch:26s} rmse {b['rmse_K']:.2f} -> {m['rmse_K']:.2f} K,"
                f" max {b['max_abs_K']:.2f} -> {m['max_abs_K']:.2f} K"
            )
    for e in rep.get("reference_exclusions", []):
        print(f"excluded {e['recording']} {e['channel']} {e['t0_s']:.0f}-{e['t1_s']:.0f} s"
              f" ({e['samples']} samples): {e['reason']}, {e['detail']}")  # fmt: skip
    for f in rep.get("findings", []):
        print(f"suspect {f['parameter']} = {f['value']:.4g}: {f['meaning']}")
    added = ", ".join(e["name"] for e in rep["effects_added"]) or "none"
    print(f"effects added: {added}")
    agree = rep.get("recording_consistency") or {}
    odd = [r["recording"] for r in agree.get("recordings", []) if r["stands_out"]]
    if odd:
        print(f"recordings whose warm-up heat stands out: {', '.join(odd)} (report.md)")
    elif agree.get("disagree"):
        print("the two recordings ask for different warm-up heat (report.md)")
    print(f"wrote {args.out / 'report.json'}, {args.out / 'report.md'}, {rep['vehicle_file']}")
    return 0
