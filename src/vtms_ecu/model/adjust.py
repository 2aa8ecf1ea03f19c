"""The adjustable parameters of a vehicle file, and how each one changes the model's parameters.

A calibration fits them; the uncertainty of the published temperatures is carried through them
(model/uncertainty.py).

All are dimensionless multipliers or shifts on the vehicle file's values, so that 1 (or 0)
is "as the file says" and a fit's result reads as a correction. They follow the thesis's
calibration order (ch. 3.3): each has the stage in which it is first fitted.

    warmup      heat distribution before the thermostat opens: heat input, heat transfer to
                coolant and oil, the split of the solid masses (their sum stays fixed, 2.4.2)
    hot         steady state with the thermostat open: radiator, air path, losses to ambient
    thermostat  opening temperature of the wax element
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from vtms_ecu.model.params import (
    BLOCK_LINER,
    CRANKCASE,
    FIRE_DECK,
    HEAD_BODY,
    VALVE_BRIDGE,
    ThermalParams,
)

STAGES = ("warmup", "hot", "thermostat")

# Solids that face the coolant and the one that holds the rest of the engine's mass
# (crankcase, bedplate, crankshaft, sump): mass moves between the two groups, sum fixed.
COOLANT_FACING = (FIRE_DECK, VALVE_BRIDGE, HEAD_BODY, BLOCK_LINER)
REST_MASS = CRANKCASE


@dataclass(frozen=True)
class CalParameter:
    name: str
    stage: str
    lo: float
    hi: float
    start: float
    doc: str


PARAMETERS: tuple[CalParameter, ...] = (
    CalParameter("heat_input_scale", "warmup", 0.3, 3.0, 1.0, "wall heat of the maps x"),
    CalParameter("htc_coolant", "warmup", 0.2, 5.0, 1.0, "solid-coolant heat transfer x"),
    CalParameter("htc_oil", "warmup", 0.2, 5.0, 1.0, "solid-oil and oil-cooler heat transfer x"),
    CalParameter(
        "mass_shift", "warmup", -0.4, 0.4, 0.0, "coolant-facing solid mass x (1 + s), sum fixed"
    ),
    CalParameter("radiator_ua", "hot", 0.2, 5.0, 1.0, "radiator UA (both sides) x"),
    CalParameter("air_path", "hot", 0.2, 5.0, 1.0, "ram and fan air speed through the core x"),
    CalParameter("ambient_loss", "hot", 0.1, 10.0, 1.0, "losses to the under-hood air x"),
    CalParameter("thermostat_offset_K", "thermostat", -15.0, 15.0, 0.0, "opening curves + K"),
)
BY_NAME = {p.name: p for p in PARAMETERS}


def defaults() -> dict[str, float]:
    return {p.name: p.start for p in PARAMETERS}


def apply(
    base: ThermalParams, values: Mapping[str, float], solid_cp: Sequence[float] | None = None
) -> ThermalParams:
    """The model parameters with the calibration's multipliers applied (unknown keys: error).

    `solid_cp` [J/(kg K)] per solid (SOLIDS order) lets the mass shift keep the sum of the
    masses fixed; without it the sum of the solids' capacities stays fixed.
    """
    v = defaults()
    for k, x in values.items():
        if k not in BY_NAME:
            raise KeyError(f"unknown calibration parameter {k!r}")
        v[k] = float(x)
    p = base
    htc_c, htc_o = v["htc_coolant"], v["htc_oil"]
    conv = tuple(
        dataclasses.replace(
            lk,
            floor_W_per_K=lk.floor_W_per_K * (htc_c if lk.flow == "coolant" else htc_o),
            ref_W_per_K=lk.ref_W_per_K * (htc_c if lk.flow == "coolant" else htc_o),
        )
        for lk in p.convection
    )
    cap = list(p.capacity_J_per_K)
    shift = v["mass_shift"]
    if shift:
        # Mass moves between the groups, each at its own specific heat: the total mass of the
        # solids stays what the file says (thesis 2.4.2), the capacities follow the materials.
        cp = list(solid_cp) if solid_cp is not None else [1.0] * (REST_MASS + 1)
        moved_kg = sum(cap[i] / cp[i] for i in COOLANT_FACING) * shift
        cap = [c * (1.0 + shift) if i in COOLANT_FACING else c for i, c in enumerate(cap)]
        cap[REST_MASS] = max(cap[REST_MASS] - moved_kg * cp[REST_MASS], 0.05 * cap[REST_MASS])
    hi = dataclasses.replace(p.heat_input, scale=p.heat_input.scale * v["heat_input_scale"])
    rad = dataclasses.replace(
        p.radiator,
        ua_air_ref_W_per_K=p.radiator.ua_air_ref_W_per_K * v["radiator_ua"],
        ua_coolant_ref_W_per_K=p.radiator.ua_coolant_ref_W_per_K * v["radiator_ua"],
        ram_coefficient=p.radiator.ram_coefficient * v["air_path"],
        natural_air_speed_m_s=p.radiator.natural_air_speed_m_s * v["air_path"],
    )
    fan = dataclasses.replace(p.fan, air_speed_m_s=p.fan.air_speed_m_s * v["air_path"])
    off = v["thermostat_offset_K"]
    th = dataclasses.replace(
        p.thermostat,
        heating_temps_K=tuple(t + off for t in p.thermostat.heating_temps_K),
        cooling_temps_K=tuple(t + off for t in p.thermostat.cooling_temps_K),
    )
    amb = tuple(g * v["ambient_loss"] for g in p.ambient_W_per_K)
    return dataclasses.replace(
        p,
        convection=conv,
        capacity_J_per_K=tuple(cap),
        heat_input=hi,
        radiator=rad,
        fan=fan,
        thermostat=th,
        ambient_W_per_K=amb,
    )
