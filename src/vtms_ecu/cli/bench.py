"""`vtms-ecu bench [SUITE] [--json] [--write-docs FILE]`: measure against the targets.

`--write-docs` also writes the report as the Markdown results file that the documentation
includes (docs/measured/SUITE.md), with the command line and commit it comes from.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import shlex
from pathlib import Path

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
    "install": "vtms_ecu.install_bench:run",
    "plant": "vtms_ecu.sim.bench:run",
}

# Environment variables that change what a suite measures: a results file names those set.
MEASURING_ENV = (
    "VTMS_BENCH_MATRIX",
    "VTMS_BENCH_RT_PRIORITY",
    "VTMS_CALIBRATION_WORKERS",
    "NPY_DISABLE_CPU_FEATURES",
    "OPENBLAS_CORETYPE",
)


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
        "--write-docs",
        type=Path,
        metavar="FILE.md",
        help="also write the figures as a Markdown results file (docs/measured/SUITE.md)",
    )
    p.set_defaults(run=run)


def command_line(args: argparse.Namespace) -> str:
    """The command that reproduces this run, with the environment that changes it."""
    env = [f"{k}={shlex.quote(os.environ[k])}" for k in MEASURING_ENV if k in os.environ]
    words = ["vtms-ecu", "bench", args.suite]
    if args.quick:
        words.append("--quick")
    if args.duration is not None:
        words += ["--duration", f"{args.duration:g}"]
    return " ".join([*env, *words])


def run(args: argparse.Namespace) -> int:
    module, func = BENCHMARKS[args.suite].split(":")
    extra = {"duration_s": args.duration} if args.duration is not None else {}
    report = getattr(importlib.import_module(module), func)(args.quick, **extra)
    if args.write_docs is not None:
        args.write_docs.parent.mkdir(parents=True, exist_ok=True)
        text = report.to_markdown(command_line(args), args.write_docs, args.quick)
        args.write_docs.write_text(text)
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
