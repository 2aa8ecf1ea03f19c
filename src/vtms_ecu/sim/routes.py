"""Routes for the plant: vehicle speed traces through the driver model, and test-bench runs.

A :class:`Route` is data: a 1 Hz speed trace (driven through the vehicle's own driver and
hybrid model, :func:`vtms_ecu.model.driver.drive`), or a sequence of bench steps (engine speed
and BMEP held, ramped between; a steady step is held until the engine is steady, as a bench
does). Functions build the standard ones; :data:`ROUTES` names them for the command line.

On the bench the engine keeps its vehicle cooling circuit; a head-wind blower gives the
radiator the air of the road speed in 5th gear at that engine speed, and the table's
``vehicle_speed_kmh`` carries that equivalent speed (the model's radiator air input).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vtms_ecu.cycles import load_cycle

from .properties import FloatArray

KMH = 1.0 / 3.6


@dataclass(frozen=True)
class BenchStep:
    """Hold ``speed_rpm`` and ``bmep_bar`` (after a ``ramp_s`` ramp from the last point) for
    ``hold_s``; a steady step is held at least ``hold_s`` and until steady, at most ``max_s``."""

    speed_rpm: float
    bmep_bar: float
    hold_s: float
    steady: bool = False
    max_s: float = 900.0
    ramp_s: float = 3.0


@dataclass(frozen=True)
class Route:
    name: str
    ambient_degC: float
    effects: tuple[str, ...] = ()
    speed_kmh: FloatArray | None = None  # 1 Hz vehicle speed trace (vehicle routes)
    bench: tuple[BenchStep, ...] = ()  # bench routes

    @property
    def label(self) -> str:
        extra = "+".join(self.effects)
        return f"{self.name}@{self.ambient_degC:g}C" + (f"+{extra}" if extra else "")


def _cycle_kmh(name: str) -> FloatArray:
    t, v = load_cycle(name)
    return np.interp(np.arange(0.0, t[-1] + 1e-9), t, v) / KMH


def nedc(ambient_degC: float = 20.0, effects: tuple[str, ...] = ()) -> Route:
    """The NEDC from a soak (1180 s)."""
    return Route("nedc", ambient_degC, effects, _cycle_kmh("nedc"))


def wltc(ambient_degC: float = 10.0, effects: tuple[str, ...] = ()) -> Route:
    """WLTC class 3b from a soak (1800 s)."""
    return Route("wltc", ambient_degC, effects, _cycle_kmh("wltc"))


def urban_stop_start(ambient_degC: float = 25.0, effects: tuple[str, ...] = ()) -> Route:
    """City driving, 1500 s: launches to 30-50 km/h, short cruises and 15-60 s stops, where
    the hybrid stops its engine (and drives electrically at low speed and light load)."""
    rng = np.random.default_rng(20)  # the route is fixed: its variation is part of its design
    parts = [np.zeros(10)]
    while sum(len(p) for p in parts) < 1500:
        top = float(rng.choice([30.0, 40.0, 50.0]))
        up = np.linspace(0.0, top, int(top / 3.6 / 1.0) + 2)  # ~1 m/s2
        cruise = np.full(int(rng.integers(15, 45)), top)
        down = np.linspace(top, 0.0, int(top / 3.6 / 0.8) + 2)[1:]
        stop = np.zeros(int(rng.integers(15, 61)))
        parts += [up, cruise, down, stop]
    return Route("urban", ambient_degC, effects, np.concatenate(parts)[:1500])


def bench_map(ambient_degC: float = 25.0, effects: tuple[str, ...] = ()) -> Route:
    """A steady operating-point map: 4 speeds x 4 loads after a warm-up, each point held until
    steady (at least 120 s; the watched temperatures change < 0.3 K over the last 60 s)."""
    steps = [BenchStep(1500.0, 5.0, 600.0, ramp_s=5.0)]  # warm-up until the thermostat works
    for rpm in (1250.0, 2000.0, 2750.0, 3500.0):
        for bmep in (2.0, 6.0, 10.0, 14.0):
            steps.append(BenchStep(rpm, bmep, 120.0, steady=True, ramp_s=5.0))
    return Route("bench_map", ambient_degC, effects, bench=tuple(steps))


def bench_transient(ambient_degC: float = 25.0, effects: tuple[str, ...] = ()) -> Route:
    """A transient bench cycle from cold, 1500 s: load steps and ramps across the map, idle and
    motoring (fuel cut) phases, as a dynamic test cell runs them."""
    rng = np.random.default_rng(21)  # fixed sequence
    steps = [BenchStep(800.0, 0.3, 60.0, ramp_s=1.0)]
    total = 60.0
    while total < 1500.0:
        kind = rng.uniform()
        if kind < 0.15:
            step = BenchStep(800.0, 0.3, float(rng.integers(15, 40)), ramp_s=2.0)
        elif kind < 0.25:
            step = BenchStep(float(rng.uniform(1500, 3000)), -1.5, float(rng.integers(8, 20)))
        else:
            step = BenchStep(
                float(rng.uniform(1100, 3800)),
                float(rng.uniform(1.0, 16.0)),
                float(rng.integers(20, 70)),
                ramp_s=float(rng.uniform(1.0, 8.0)),
            )
        steps.append(step)
        total += step.hold_s + step.ramp_s
    return Route("bench_transient", ambient_degC, effects, bench=tuple(steps))


#: Route name -> builder(ambient_degC, effects); the ``vtms-ecu sim plant --route`` choices.
ROUTES: dict[str, Callable[..., Route]] = {
    "nedc": nedc,
    "wltc": wltc,
    "urban": urban_stop_start,
    "bench_map": bench_map,
    "bench_transient": bench_transient,
}


def standard_routes() -> tuple[Route, ...]:
    """The five vehicle routes of the accuracy figures (docs/accuracy.md)."""
    return (
        nedc(20.0),
        wltc(10.0),
        urban_stop_start(25.0),
        nedc(5.0, ("cabin_heater",)),
        wltc(25.0, ("underhood_convection",)),
    )
