"""The reference plant's effects, at the sizes of the per-effect proof, on the proof's routes.

Issue 7 asks for each library effect in the plant "at a size that moves the coolant
engine-out channel by a few K", and the proof can only name an effect the validation data
see. Both are properties of the plant and the route design, checked here without the loop
(the loop itself runs in the matrix benchmark, `VTMS_BENCH_MATRIX=1 vtms-ecu bench
calibration`).
"""

from __future__ import annotations

import numpy as np
import pytest

from vtms_ecu.calibration import plant
from vtms_ecu.vehicle import load_vehicle

CHANNEL = "coolant_engine_out_degC"


def _moves_K(vehicle, base, route, ambient, effect):
    """Peak change of the channel the effect causes: the true outlet, or for an effect on
    the measurement the measured channel (the same seed: the noise cancels)."""
    run = plant.run_plant(vehicle, route, ambient, (effect,))
    if effect.filters_measurement:
        d = run.recording.measured_K[CHANNEL] - base.recording.measured_K[CHANNEL]
    else:
        d = run.true_K - base.true_K
    return float(np.max(np.abs(d)))


@pytest.fixture(scope="module")
def moves():
    vehicle = load_vehicle()
    roles = {"calibration": plant.CALIBRATION_ROUTES, "validation": plant.VALIDATION_ROUTES}
    base = {ra: plant.run_plant(vehicle, *ra) for routes in roles.values() for ra in routes}
    return {
        name: {
            role: max(_moves_K(vehicle, base[r, a], r, a, effect) for r, a in routes)
            for role, routes in roles.items()
        }
        for name, effect in plant.PLANT_EFFECTS.items()
    }


@pytest.mark.slow
def test_every_plant_effect_moves_the_channel_by_a_few_kelvin(moves):
    for name, by_role in moves.items():
        peak = max(by_role.values())
        # "A few K": well above the 0.1 K quantum and the model's own floor (about 0.6 K
        # rms on these routes), and not a caricature of the effect.
        assert 1.5 <= peak <= 20.0, (name, by_role)


@pytest.mark.slow
def test_calibration_and_validation_routes_both_see_every_effect(moves):
    for name, by_role in moves.items():
        # Ten quanta of the sensor: an effect the validation routes do not exercise cannot
        # earn its place there, and one the calibration routes miss cannot be fitted.
        assert min(by_role.values()) >= 1.0, (name, by_role)
