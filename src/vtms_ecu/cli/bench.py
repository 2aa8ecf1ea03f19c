"""`vtms-ecu bench [SUITE] [--json]`: measure speed and memory against the targets."""

from __future__ import annotations

import argparse
import importlib
import json
import sys

# Suite name -> "module:function"; the function takes quick: bool and returns a Report.
BENCHMARKS: dict[str, str] = {
    "model": "vtms_ecu.model_bench:run",
    "service": "vtms_ecu.service.bench:run",
    "persistence": "vtms_ecu.persistence.bench:run",
    "observer": "vtms_ecu.observer_bench:run",
    "replay": "vtms_ecu.replay.bench:run",
    "recordings": "vtms_ecu.replay.bench_recordings:run",
    "calibration": "vtms_ecu.calibration.bench:run",
    "fleet": "vtms_ecu.fleet.bench:run",
}


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("bench", help="benchmarks: figures compared with their targets")
    p.add_argument(
        "suite", nargs="?", default="model", choices=sorted(BENCHMARKS), help="default: model"
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--quick", action="store_true", help="shorter runs (a smoke test, not the figures)"
    )
    p.add_argument("--duration", type=float, help="run length [s] of timed suites (service: 600)")
    p.add_argument(
        "--source",
        choices=("contract", "j1939", "obd2"),
        help="service: the input traffic and map (default: contract)",
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    module, func = BENCHMARKS[args.suite].split(":")
    extra: dict[str, object] = {"duration_s": args.duration} if args.duration is not None else {}
    if args.source is not None:
        if args.suite != "service":
            print("error: --source is for the service suite", file=sys.stderr)
            return 2
        extra["source"] = args.source
    report = getattr(importlib.import_module(module), func)(args.quick, **extra)
    if args.json:
        print(json.dumps(report.as_dict()))
    else:
        print(f"benchmark {report.suite}")
        for key, value in report.figures.items():
            print(
                f"  {key:38s} {value:.4g}" if isinstance(value, float) else f"  {key:38s} {value}"
            )
        for c in report.checks:
            print(
                f"  {'PASS' if c.passed else 'FAIL'}  {c.name} = {c.value:.4g} {c.unit}"
                f" (target {c.op} {c.target:g})"
            )
    return 0 if report.passed else 1
