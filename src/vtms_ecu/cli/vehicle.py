"""`vtms-ecu vehicle`: play the vehicle on a CAN bus (the daemon's input frames)."""

from __future__ import annotations

import argparse
import logging
import threading

from vtms_ecu.cli.run import add_bus_arguments, install_stop_handlers
from vtms_ecu.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "vehicle",
        help="simulate the vehicle: send EngineData, VehicleData, CoolantData on a bus",
        description="Drive a cycle with the driver/vehicle model and send the input frames "
        "of vtms-ecu at their cycle times (E2E protected) until SIGTERM/SIGINT. The cycle "
        "starts again at its end unless --once.",
    )
    add_bus_arguments(p)
    p.add_argument("--cycle", default="nedc", help="nedc | wltc | constant:KMH:SECONDS | FILE.csv")
    p.add_argument(
        "--speed", type=float, default=1.0, help="time acceleration of the cycle (default 1)"
    )
    p.add_argument("--ambient", type=float, default=20.0, help="ambient temperature [degC]")
    p.add_argument(
        "--initial-temp", type=float, help="initial engine temperature [degC] (default ambient)"
    )
    p.add_argument("--vehicle", help="vehicle file (default: the packaged reference vehicle)")
    p.add_argument("--dbc", help="DBC file (default: the packaged contract)")
    p.add_argument("--once", action="store_true", help="stop at the end of the cycle")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from vtms_ecu.service.lean import import_can_lean

    import_can_lean()
    from vtms_ecu.canio.dbc import load_database
    from vtms_ecu.canio.units import degc_to_K
    from vtms_ecu.service.clock import MonotonicClock
    from vtms_ecu.service.daemon import BusLink, BusSpec, open_bus
    from vtms_ecu.service.logfmt import kv
    from vtms_ecu.service.vehicle_sim import VehicleSim, run_live
    from vtms_ecu.vehicle import load_vehicle

    if not 0.01 <= args.speed <= 1000.0:
        raise ConfigError(f"--speed: {args.speed:g} outside [0.01, 1000]")
    if not -50.0 <= args.ambient <= 60.0:
        raise ConfigError(f"--ambient: {args.ambient:g} outside [-50, 60] degC")
    stop = threading.Event()
    install_stop_handlers(stop)
    db = load_database(args.dbc)
    sim = VehicleSim(
        db,
        load_vehicle(args.vehicle),
        args.cycle,
        degc_to_K(args.ambient),
        initial_K=degc_to_K(args.initial_temp) if args.initial_temp is not None else None,
        speed=args.speed,
        loop=not args.once,
    )
    spec = BusSpec(
        args.interface or "socketcan",
        args.channel or "vcan0",
        bool(args.fd),
        args.bitrate,
        # It only sends: one exact filter on an ID nobody uses keeps the receive queue empty.
        can_filters=({"can_id": 0x1FFFFFFF, "can_mask": 0x1FFFFFFF, "extended": True},),
    )
    clock = MonotonicClock()
    link = BusLink(lambda: open_bus(spec), clock, name=spec.describe())
    link.open()
    log = logging.getLogger("vtms_ecu.service.vehicle_sim")
    log.info(kv("vehicle_started", bus=spec.describe(), cycle=args.cycle, speed=args.speed))
    until = clock.now_ns() + round(args.duration * 1e9) if args.duration is not None else None
    try:
        run_live(sim, link, clock, stop, until)
    finally:
        link.close()
    log.info(kv("vehicle_stopped", frames=sim.frames_sent, **link.counters))
    return 0
