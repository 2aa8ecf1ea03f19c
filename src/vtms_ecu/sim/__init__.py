"""An engine thermal plant of its own, to measure the model against (offline; numpy, scipy).

The plant shares nothing with the model in ``vtms_ecu.model`` but the car: it takes the
engine's physical description (``[engine]`` of a vehicle file: displacement, fuel, rated
point) and the vehicle's driver/hybrid model (``model.driver``) for the operating point, and
builds its own cells, laws and integrator (no import of ``model.network``, ``model.laws`` or
``model.linalg``; a test checks it). How it differs from the model: docs/accuracy.md.

Public API (stable)
-------------------
``run_route(vehicle, route, *, seed=0, dt_s=0.1, sample_s=1.0, faults=None, initial=None)``
    -> :class:`PlantRun` with ``.table`` (DataFrame in the generic import columns plus the
    reference channels ``valve_bridge_degC``, ``head_jacket_coolant_degC``, ``oil_temp_degC``),
    ``.truth`` (the true temperatures at the channels' places, no lag or noise, same times),
    ``.trace`` (:class:`PlantTrace`: every cell, thermostat, flows, energy ledger) and
    ``.write(out_dir, stem=None) -> (table.csv, table.truth.csv)``.
``ROUTES``: name -> builder ``(ambient_degC, effects) -> Route`` (nedc, wltc, urban,
    bench_map, bench_transient); ``standard_routes()``: the five routes of the accuracy table.
``PLANT_EFFECTS``: name -> effect class (cabin_heater, egr_cooler, underhood_convection,
    radiator_fouling, early_thermostat, transmission_oil_warmer); ``make_effects(names)``.
``SensorModel(time_constant_s, noise_K, quantum_K, faults)``.measure(time_s, true_K, rng,
    at_s=None); ``SensorFault(kind, start_s, end_s, value)`` with kind gap, stuck,
    open_circuit or jump; presets ``PRODUCTION_COOLANT``, ``THERMOCOUPLE``, ``OIL_SENDER``;
    ``first_order_lag(time_s, u, tau_s)``.
``Plant(vehicle, effects=()).simulate(PlantInputs, initial=None) -> PlantTrace`` for custom
    operating points (``PlantInputs.from_drive(drive_trace, ambient_K, dt_s)``).
``CHANNELS``: measured column -> (plant cell, sensor model).

Glossary (SI inside; degC, rpm, bar, km/h only in the tables): ``temps_K`` cell
temperatures, ``energy_J`` heat through each boundary (+ in), ``stored_J`` sum C dT.
"""

from __future__ import annotations

from .effects import PLANT_EFFECTS, PlantEffect, make_effects
from .plant import Plant
from .records import PlantInputs, PlantState, PlantTrace
from .routes import ROUTES, BenchStep, Route, standard_routes
from .run import CHANNELS, PlantRun, run_route
from .sensors import (
    OIL_SENDER,
    PRODUCTION_COOLANT,
    THERMOCOUPLE,
    SensorFault,
    SensorModel,
    first_order_lag,
)

__all__ = [
    "CHANNELS",
    "OIL_SENDER",
    "PLANT_EFFECTS",
    "PRODUCTION_COOLANT",
    "ROUTES",
    "THERMOCOUPLE",
    "BenchStep",
    "Plant",
    "PlantEffect",
    "PlantInputs",
    "PlantRun",
    "PlantState",
    "PlantTrace",
    "Route",
    "SensorFault",
    "SensorModel",
    "first_order_lag",
    "make_effects",
    "run_route",
    "standard_routes",
]
