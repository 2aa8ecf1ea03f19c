"""`vtms-ecu import TABLE --preset P --vehicle FILE --out LOG`: a measured table -> a CAN log."""

from __future__ import annotations

import argparse
import sys

from vtms_ecu.recordings import LOG_FORMATS, PRESET_NAMES


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "import",
        help="turn a measured table (OBD-II, generic CSV) into a CAN log in the service's DBC",
        description="Reads TABLE with a preset, estimates BMEP from air flow for the OBD "
        "presets (through the vehicle file), and writes the input messages at their DBC cycle "
        "times with E2E counters and CRCs. Log format by the suffix of --out: "
        + ", ".join(sorted(LOG_FORMATS)),
    )
    p.add_argument("table", help="the measured table (CSV)")
    p.add_argument("--preset", required=True, choices=sorted(PRESET_NAMES))
    p.add_argument("--vehicle", help="vehicle file (default: the reference vehicle)")
    p.add_argument("--out", required=True, help="the CAN log to write")
    p.add_argument(
        "--ambient-degc", type=float, help="ambient temperature where the table has none"
    )
    p.add_argument(
        "--lambda",
        dest="excess_air_ratio",
        type=float,
        help="excess-air ratio for BMEP from air flow (default 1 petrol, 2 diesel)",
    )
    p.add_argument("--dbc", help="DBC file (default: the packaged vtms_ecu.dbc)")
    p.set_defaults(run=run, requires=("offline",))


def run(args: argparse.Namespace) -> int:
    from vtms_ecu.canio.dbc import load_database
    from vtms_ecu.recordings import import_recording
    from vtms_ecu.vehicle import load_vehicle

    options: dict[str, float] = {}
    if args.ambient_degc is not None:
        options["ambient_degC"] = args.ambient_degc
    if args.excess_air_ratio is not None:
        options["excess_air_ratio"] = args.excess_air_ratio
    vehicle = load_vehicle(args.vehicle)
    db = load_database(args.dbc) if args.dbc else load_database()
    s = import_recording(args.table, args.preset, args.out, vehicle, db, **options)
    for line in s.repairs:
        print(f"warning: {line}", file=sys.stderr)
    print(
        f"{args.table} ({args.preset}): {s.rows} rows, {s.duration_s:.1f} s -> {s.frames} frames "
        f"({', '.join(s.messages)}) in {s.out}"
    )
    return 0
