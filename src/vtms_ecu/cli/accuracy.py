"""`vtms-ecu accuracy TABLE... --vehicle FILE`: published temperatures against bench references."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from vtms_ecu.config import ServiceConfig


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "accuracy",
        help="score the published virtual temperatures against reference channels (and truth)",
        description="Imports each TABLE with the generic preset, replays it through the "
        "service core as the daemon runs it, and scores ValveBridgeTemp, StagnantCoolantTemp, "
        "CoolantTempEngineOutModel and OilTempModel against the table's reference channels "
        "(valve_bridge_degC, head_jacket_coolant_degC, oil_temp_degC, and --channel-map) and "
        "against TABLE.truth.csv when it exists: RMSE, max, bias, share within 2 sigma (when "
        "the service publishes sigma), per phase and qualifier. Flawed reference samples "
        "(gaps, out of range, stuck, jumps, lag) are excluded and reported.",
    )
    p.add_argument("tables", nargs="+", metavar="TABLE")
    p.add_argument("--vehicle", help="vehicle file (default: the reference vehicle)")
    p.add_argument("--config", help="service configuration TOML (dbc, vehicle, dt_s)")
    p.add_argument("--out", help="folder for accuracy.json and the plots")
    p.add_argument(
        "--channel-map",
        action="append",
        default=[],
        metavar="COLUMN=OUTPUT",
        help="score table COLUMN against published OUTPUT (repeatable)",
    )
    p.add_argument(
        "--by-phase",
        action="store_true",
        help="also print RMSE / max per phase (warm-up, hot, engine off)",
    )
    p.add_argument(
        "--sigma-table",
        action="store_true",
        help="also print the sigma's figures against the truth as a Markdown table "
        "(within 2 sigma and median band on qualifier 0/1, Valid, Valid beyond 3 sigma, RMSE)",
    )
    p.add_argument(
        "--fit-structure",
        action="store_true",
        help="instead of scoring: fit the vehicle file's [uncertainty.structure] terms on the "
        "TABLEs (each with its truth file; docs/sigma.md) and print them as TOML; with --out "
        "each table's recorded sigma parts are written as NAME.sigma_parts.npz, which later "
        "fits take as a TABLE without replaying it",
    )
    p.set_defaults(run=run, requires=("offline",))


def _channel_map(specs: list[str]) -> dict[str, str]:
    from vtms_ecu.accuracy import OUTPUTS
    from vtms_ecu.errors import ConfigError

    out: dict[str, str] = {}
    for spec in specs:
        column, sep, output = spec.partition("=")
        if not sep or not column or output not in OUTPUTS:
            raise ConfigError(f"--channel-map {spec!r}: COLUMN=OUTPUT, OUTPUT one of {OUTPUTS}")
        out[column] = output
    return out


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tqdm import tqdm

    from vtms_ecu.accuracy import evaluate_table
    from vtms_ecu.accuracy.evaluate import TRUTH_SUFFIX
    from vtms_ecu.accuracy.report import (
        phase_lines,
        plot_route,
        sigma_lines,
        table_lines,
        write_json,
    )
    from vtms_ecu.config import load_config
    from vtms_ecu.service.core import ServiceCore

    mapping = _channel_map(args.channel_map)
    # a truth file is read beside its table, not scored as a table (DIR/*.csv names both)
    args.tables = [t for t in args.tables if not str(t).endswith(TRUTH_SUFFIX)]
    config = load_config(args.config, cli={"vehicle": args.vehicle})
    if args.fit_structure:
        return _fit_structure(args, config)
    results = []
    skipped = []
    for table in tqdm(args.tables, unit="table", disable=None, leave=False, file=sys.stderr):
        core = ServiceCore.from_config(config)  # a fresh service per table: a cold start
        result = evaluate_table(table, core, mapping)
        if result is None:
            skipped.append(table)
        else:
            results.append(result)
    for table in skipped:
        print(f"warning: {table}: no reference channel and no truth file: not scored")
    if not results:
        print("error: no table with a reference channel or a truth file", file=sys.stderr)
        return 2
    for line in table_lines(results):
        print(line)
    if args.by_phase:
        print()
        print("RMSE / max |error| [K] (ticks) per phase, qualifiers 0-2:")
        for line in phase_lines(results):
            print(line)
    if args.sigma_table:
        print()
        for line in sigma_lines(results):
            print(line)
    sigma = any(any(r.summary["sigma_available"].values()) for r in results)
    print(
        "vs ref: against the table's reference channels (what a bench measures); vs truth: "
        "against the plant's true temperatures. Ticks with qualifier 0-2, all phases; in2s, "
        "2s (the median 2-sigma band, K) and V>3s need the published sigma"
        + ("" if sigma else " (not published by this service: n/a)")
        + "."
    )
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        header = {
            "command": " ".join(
                ["vtms-ecu accuracy", *args.tables]
                + [f"--vehicle {args.vehicle}"] * bool(args.vehicle)
                + [f"--config {args.config}"] * bool(args.config)
                + [f"--channel-map {m}" for m in args.channel_map]
                + [f"--out {args.out}"]
            ),
            "vehicle": str(config.vehicle) if config.vehicle else "packaged reference vehicle",
            "scored_against": {
                "reference": "the table's measured reference channels",
                "truth": "the <table>.truth.csv beside the table (true temperatures)",
            },
        }
        write_json(results, out / "accuracy.json", header)
        for r in results:
            plot_route(r, out / f"{r.name}.png")
        print(f"accuracy.json and {len(results)} plot(s) in {out}")
    return 0


def _fit_structure(args: argparse.Namespace, config: ServiceConfig) -> int:
    import json
    from pathlib import Path

    from tqdm import tqdm

    from vtms_ecu.accuracy.structure import (
        RECORD_SUFFIX,
        RouteRecord,
        fit_structure,
        record_table,
        structure_toml,
    )
    from vtms_ecu.canio.dbc import load_database
    from vtms_ecu.inputmap import load_input_map
    from vtms_ecu.vehicle import load_vehicle

    vehicle = load_vehicle(config.vehicle)
    db = load_database(config.dbc)
    inputs = load_input_map(
        config.inputs,
        db,
        vehicle_max_torque_Nm=vehicle.engine.max_torque_Nm,
    )
    records = [
        RouteRecord.load(Path(t))
        if str(t).endswith(RECORD_SUFFIX)
        else record_table(t, db, vehicle, dt_s=config.dt_s, inputs=inputs)
        for t in tqdm(args.tables, unit="table", disable=None, leave=False, file=sys.stderr)
    ]
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        for r in records:
            r.save(out / f"{r.name}{RECORD_SUFFIX}")
    fits = fit_structure(records, dict(vehicle.uncertainty.limits_K))
    for fit in fits:
        print(f"{fit.output}: {fit.candidates} grid point(s) meet the criteria on every table")
        for name, sc in fit.scores.items():
            print(
                f"  {name[:34]:34s} within 2 sigma {100 * sc.within_2sigma:5.1f} %  "
                f"Valid {sc.valid:6d}  Valid beyond 3 sigma {100 * sc.valid_beyond_3sigma:.2f} %"
                f"  median band {sc.median_band_K:.1f} K"
            )
    print()
    for line in structure_toml(fits, vehicle.uncertainty):
        print(line)
    if args.out:
        doc = {
            "tables": list(args.tables),
            "fits": [fit.as_dict() for fit in fits],
        }
        (out / "structure.json").write_text(json.dumps(doc, indent=2) + "\n")
        print(f"structure.json and {len(records)} record(s) in {out}")
    return 0 if all(f.terms is not None for f in fits) else 1
