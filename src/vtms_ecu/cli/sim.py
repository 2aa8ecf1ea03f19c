"""`vtms-ecu sim plant`: drive a route with the independent test plant -> table + truth CSVs."""

from __future__ import annotations

import argparse

# The registries' names (vtms_ecu.sim.ROUTES, PLANT_EFFECTS), spelt out so that building the
# parser imports no offline library; a test keeps them equal.
ROUTE_NAMES = ("bench_map", "bench_transient", "nedc", "urban", "wltc")
EFFECT_NAMES = (
    "cabin_heater",
    "early_thermostat",
    "egr_cooler",
    "radiator_fouling",
    "transmission_oil_warmer",
    "underhood_convection",
)


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "sim",
        help="the independent test plant: measured tables with reference channels and truth",
        description="Tools of the test plant (vtms_ecu.sim), an engine model of its own that "
        "the service's model is measured against.",
    )
    tools = p.add_subparsers(dest="sim_command", metavar="TOOL", required=True)
    plant = tools.add_parser(
        "plant",
        help="drive a route with the plant, write TABLE.csv and TABLE.truth.csv",
        description="Writes a generic table (the columns of `vtms-ecu import --preset "
        "generic`, plus the reference channels valve_bridge_degC, head_jacket_coolant_degC, "
        "oil_temp_degC) and its truth (the true temperatures, no lag or noise).",
    )
    which = plant.add_mutually_exclusive_group(required=True)
    which.add_argument("--route", choices=ROUTE_NAMES)
    which.add_argument(
        "--standard",
        action="store_true",
        help="the five routes of the accuracy figures (cold NEDC 20 C, WLTC 10 C, urban "
        "stop-start 25 C, NEDC 5 C with cabin heater, WLTC 25 C with under-hood convection)",
    )
    plant.add_argument("--ambient", type=float, help="ambient [degC] (default: the route's)")
    plant.add_argument(
        "--effect", action="append", default=[], choices=EFFECT_NAMES, help="repeatable"
    )
    plant.add_argument("--vehicle", help="vehicle file for engine data and driver (default: ref.)")
    plant.add_argument("--out", required=True, help="output folder")
    plant.add_argument("--name", help="file stem (default from route, ambient, effects)")
    plant.add_argument("--seed", type=int, default=0)
    plant.add_argument("--dt", type=float, default=0.1, help="integration step [s]")
    plant.add_argument("--sample-s", type=float, default=1.0, help="table row period [s]")
    plant.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="CHANNEL:KIND:START:END[:VALUE]",
        help="a sensor fault (kind gap, stuck, open_circuit, jump; times in s); repeatable",
    )
    plant.set_defaults(run=run, requires=("offline",))


def _faults(specs: list[str]) -> dict[str, tuple[object, ...]]:
    from vtms_ecu.errors import ConfigError
    from vtms_ecu.sim import CHANNELS, SensorFault

    out: dict[str, list[object]] = {}
    for spec in specs:
        parts = spec.split(":")
        try:
            if len(parts) not in (4, 5) or parts[0] not in CHANNELS:
                raise ValueError(f"channel one of {list(CHANNELS)}")
            value = float(parts[4]) if len(parts) == 5 else 0.0
            fault = SensorFault(parts[1], float(parts[2]), float(parts[3]), value)
        except ValueError as exc:
            raise ConfigError(f"--fault {spec!r}: CHANNEL:KIND:START:END[:VALUE] ({exc})") from None
        out.setdefault(parts[0], []).append(fault)
    return {k: tuple(v) for k, v in out.items()}


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from vtms_ecu.errors import ConfigError
    from vtms_ecu.sim import ROUTES, run_route, standard_routes
    from vtms_ecu.vehicle import load_vehicle

    if args.dt <= 0 or args.sample_s <= 0 or args.sample_s < args.dt:
        raise ConfigError("--dt and --sample-s must be > 0, --sample-s at least --dt")
    vehicle = load_vehicle(args.vehicle)
    if args.standard:
        routes = list(standard_routes())
        if args.ambient is not None or args.effect or args.name:
            raise ConfigError("--standard takes no --ambient, --effect or --name")
    else:
        route = ROUTES[args.route](effects=tuple(args.effect))
        if args.ambient is not None:
            route = dataclasses.replace(route, ambient_degC=args.ambient)
        routes = [route]
    faults = _faults(args.fault)
    for route in routes:
        result = run_route(
            vehicle, route, seed=args.seed, dt_s=args.dt, sample_s=args.sample_s, faults=faults
        )
        table, truth = result.write(args.out, args.name)
        tr = result.trace
        print(
            f"{route.label}: {tr.time_s[-1]:.0f} s -> {table} ({len(result.table)} rows), "
            f"{truth}; energy balance residual {tr.energy_residual_J:.2e} J of "
            f"{sum(abs(v) for v in tr.energy_J.values()):.3e} J"
        )
    return 0
