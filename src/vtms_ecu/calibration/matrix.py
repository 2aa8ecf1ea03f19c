"""The per-effect proof: each library effect in the reference plant, absent from the model.

For every effect the plant runs with it switched on; the loop must name it first and bring
the validation RMSE of coolant engine-out down by at least half, or to within 0.3 K of what
the same calibration reaches on plant data without any effect.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

from vtms_ecu.calibration import fit as ft
from vtms_ecu.calibration import plant
from vtms_ecu.calibration.loop import LoopResult, run_loop
from vtms_ecu.vehicle import Vehicle

CHANNEL = "coolant_engine_out_degC"
WITHIN_K = 0.3  # of the no-effect calibration's RMSE: the proof's pass criterion


def plant_setup(vehicle: Vehicle, dt_s: float = 1.0) -> ft.Setup:
    return ft.Setup(
        base=dataclasses.replace(vehicle.thermal, effects=()),
        solid_cp=plant.vehicle_solid_cp(vehicle),
        dt_s=dt_s,
    )


def loop_on_plant(
    vehicle: Vehicle,
    effect_names: Sequence[str],
    setup: ft.Setup | None = None,
    cal_routes: plant.Routes = plant.CALIBRATION_ROUTES,
    val_routes: plant.Routes = plant.VALIDATION_ROUTES,
    **kw: Any,
) -> tuple[LoopResult, float, float]:
    """Run the loop on plant data with the named effects; (result, baseline, final val RMSE)."""
    setup = setup or plant_setup(vehicle)
    effects = [plant.PLANT_EFFECTS[n] for n in effect_names]
    cal, val = plant.plant_datasets(vehicle, effects, 0, cal_routes, val_routes)
    lr = run_loop(setup, cal, val, **kw)
    base = ft.metrics(ft.predict_all(setup, lr.baseline, val), [CHANNEL])[CHANNEL]["rmse_K"]
    final = ft.metrics(ft.predict_all(setup, lr.final, val), [CHANNEL])[CHANNEL]["rmse_K"]
    return lr, base, final


def effect_matrix(vehicle: Vehicle, names: Sequence[str] | None = None) -> list[dict[str, Any]]:
    _, _, reference = loop_on_plant(vehicle, ())
    rows = []
    for name in names or plant.PLANT_EFFECTS:
        lr, base, final = loop_on_plant(vehicle, (name,))
        first = lr.added[0].name if lr.added else None
        ok = first == name and (final <= 0.5 * base or final <= reference + WITHIN_K)
        rows.append({
            "effect": name,
            "first_added": first,
            "added": [e.name for e in lr.added],
            "baseline_rmse_K": base,
            "final_rmse_K": final,
            "reference_rmse_K": reference,
            "passed": ok,
        })  # fmt: skip
    return rows
