"""The energy accounting with the optional effects: every effect's heat is booked."""

from __future__ import annotations

import dataclasses

import pytest

from vtms_ecu.model.effects import EFFECTS, Effect, with_effects
from vtms_ecu.model.simulate import summarize
from vtms_ecu.offline import run_cycle
from vtms_ecu.vehicle import Vehicle, load_vehicle

COLD_K = 273.15 - 7.0  # a cold start: the cabin heater and the cold-oil friction work hard
WARM_K, HOT_K = 273.15 + 30.0, 273.15 + 95.0  # a hot restart: the thermostat is open


def sized(cls: type[Effect]) -> Effect:
    """An effect at a quarter of its parameters' ranges: large enough to matter."""
    return cls(tuple(p.lo + 0.25 * (p.hi - p.lo) for p in cls.parameters))


def with_library(vehicle: Vehicle, effects: list[Effect]) -> Vehicle:
    return dataclasses.replace(vehicle, thermal=with_effects(vehicle.thermal, effects))


def balance(vehicle: Vehicle, hot: bool = False) -> dict[str, float | None]:
    """A cold NEDC, or (hot) one from a warm engine on a warm day: the radiator works."""
    if hot:
        _, result = run_cycle(vehicle, "nedc", WARM_K, initial_K=HOT_K)
    else:
        _, result = run_cycle(vehicle, "nedc", COLD_K)
    return summarize(result)


@pytest.fixture(scope="module")
def vehicle() -> Vehicle:
    return load_vehicle()


@pytest.fixture(scope="module")
def plain(vehicle: Vehicle) -> dict[str, float | None]:
    return balance(vehicle)


def closes(s: dict[str, float | None]) -> bool:
    heat_in, rejected, err = s["heat_input_MJ"], s["rejected_MJ"], s["energy_balance_error_J"]
    assert heat_in is not None and rejected is not None and err is not None
    # Round-off: ~1e4 steps of ~1e6 J stored energy differences accumulate ~1e-4 J; 1e-9 of
    # the ~1e7 J turned over leaves room for that and catches any missed flow (>= 1 J).
    return abs(err) < 1e-9 * (heat_in + rejected) * 1e6


def test_balance_closes_over_a_cold_nedc_with_every_effect_on(vehicle, plain) -> None:
    effects = [sized(cls) for cls in EFFECTS.values()]
    on = balance(with_library(vehicle, effects))
    assert closes(plain) and closes(on)
    # The effects move heat by far more than the tolerance: the test would see a missed one.
    assert abs(on["rejected_MJ"] - plain["rejected_MJ"]) > 0.1  # type: ignore[operator]


@pytest.mark.parametrize("name", sorted(EFFECTS))
def test_each_effect_books_its_heat_by_its_role(vehicle, name) -> None:
    cls = EFFECTS[name]
    for hot in (False, True):
        plain, on = balance(vehicle, hot), balance(with_library(vehicle, [sized(cls)]), hot)
        assert closes(on)
        # An effect that puts heat in raises the heat input; one that takes heat out (or, like
        # warmer radiator air, holds it back) changes the rejected heat. 1 kJ: far above
        # round-off, far below what any of these effects moves where it acts.
        key = "heat_input_MJ" if cls.heat_role == "input" else "rejected_MJ"
        if abs(on[key] - plain[key]) > 1e-3:  # type: ignore[operator]
            return
    # Effects without runtime terms (parameter changes, sensor filters) book nothing.
    assert not cls.has_terms, f"{name}: no heat booked on a cold or a hot NEDC"
