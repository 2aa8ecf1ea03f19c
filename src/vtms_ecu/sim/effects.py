"""Effects the plant can switch on, each in a physical form of its own; none is declared to
the model. A registry, name -> class, as the user chooses between them.

- ``cabin_heater``: fresh air (0.07 kg/s, blower on full) through the heater core, a cross-flow
  epsilon-NTU exchanger on the heater branch's coolant (heat = eps C_min (T_in - T_air)).
- ``egr_cooler``: cooled EGR at part load: up to 30 % of the air flow recirculated below 3 bar
  BMEP, none above 8 bar or outside 1000-3000 rpm; the gas gives eps = 0.8 of its enthalpy over
  the coolant to the cooler's water side.
- ``underhood_convection``: a stronger forced convection from the engine's outer surfaces
  (a fan shroud and underbody that push more air over the block: x4 the forced coefficient
  and twice the under-hood air speed).
- ``radiator_fouling``: air-side fouling of the core (insects, dust): 35 % less air-side UA.
- ``early_thermostat``: a thermostat whose wax opens 8 K early (wrong part or aged element).
- ``transmission_oil_warmer``: a coolant-to-gearbox-oil exchanger (2 l of oil and the case's
  warm mass) on the heater return: it takes heat from the coolant during the warm-up and
  gives back the gearbox's own losses once the gearbox is the warmer. Not in the model's
  effect library.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

from .components import PlantParams, crossflow_effectiveness
from .layout import IDX
from .properties import AIR_CP_J_PER_KGK, COOLANT_CP_J_PER_KGK, GAS_CP_J_PER_KGK, FloatArray

RPM = math.pi / 30.0


class StepContext(NamedTuple):
    """What an effect may read for one step (state at the step's start, inputs of the step)."""

    temps_K: FloatArray
    engine_speed_rad_s: float
    bmep_Pa: float
    firing: bool
    vehicle_speed_m_s: float
    ambient_K: float
    underhood_K: float
    exhaust_K: float
    mdot_air_kg_s: float
    flows_kg_s: dict[str, float]
    wheel_power_W: float


class Term(NamedTuple):
    """One heat term. kind: 'boundary' (g (T_b - T[node])), 'inlet' (g (T_b - T[other]) into
    node: an exchanger on its inlet temperature), 'link' (conductance node-other) or 'source'
    (g watts into node). Boundary and source terms are booked under ``key``."""

    kind: str
    node: int
    other: int
    g: float
    temp_K: float
    key: str


@dataclass(frozen=True)
class PlantEffect:
    name: ClassVar[str] = ""

    def modify(self, params: PlantParams) -> PlantParams:
        return params

    def terms(self, ctx: StepContext) -> tuple[Term, ...]:
        return ()


@dataclass(frozen=True)
class CabinHeater(PlantEffect):
    name: ClassVar[str] = "cabin_heater"
    air_kg_s: float = 0.07
    ua_W_per_K: float = 320.0

    def terms(self, ctx: StepContext) -> tuple[Term, ...]:
        c_c = ctx.flows_kg_s["heater"] * COOLANT_CP_J_PER_KGK
        c_a = self.air_kg_s * AIR_CP_J_PER_KGK
        c_min, c_max = min(c_c, c_a), max(c_c, c_a)
        if c_min <= 0.0:
            return ()
        g = crossflow_effectiveness(self.ua_W_per_K / c_min, c_min / c_max) * c_min
        core, inlet = IDX["heater_core"], IDX["heater_hose_1"]
        return (Term("inlet", core, inlet, g, ctx.ambient_K, "heater_air"),)


@dataclass(frozen=True)
class EgrCooler(PlantEffect):
    name: ClassVar[str] = "egr_cooler"
    max_rate: float = 0.30
    effectiveness: float = 0.8
    full_below_Pa: float = 3.0e5
    none_above_Pa: float = 8.0e5

    def terms(self, ctx: StepContext) -> tuple[Term, ...]:
        n = ctx.engine_speed_rad_s
        if not ctx.firing or not 1000 * RPM <= n <= 3000 * RPM:
            return ()
        x = (self.none_above_Pa - ctx.bmep_Pa) / (self.none_above_Pa - self.full_below_Pa)
        rate = self.max_rate * min(max(x, 0.0), 1.0)
        g = rate * ctx.mdot_air_kg_s * GAS_CP_J_PER_KGK * self.effectiveness
        if g <= 0.0:
            return ()
        return (Term("boundary", IDX["egr_water"], -1, g, ctx.exhaust_K, "egr_gas"),)


@dataclass(frozen=True)
class UnderhoodConvection(PlantEffect):
    name: ClassVar[str] = "underhood_convection"
    factor: float = 4.0

    def modify(self, params: PlantParams) -> PlantParams:
        return dataclasses.replace(
            params,
            outer_forced_coeff=params.outer_forced_coeff * self.factor,
            underhood_air_factor=params.underhood_air_factor * 2.0,
        )


@dataclass(frozen=True)
class RadiatorFouling(PlantEffect):
    name: ClassVar[str] = "radiator_fouling"
    loss: float = 0.35

    def modify(self, params: PlantParams) -> PlantParams:
        ua = params.radiator_ua_air_W_per_K * (1.0 - self.loss)
        return dataclasses.replace(params, radiator_ua_air_W_per_K=ua)


@dataclass(frozen=True)
class EarlyThermostat(PlantEffect):
    name: ClassVar[str] = "early_thermostat"
    shift_K: float = 8.0

    def modify(self, params: PlantParams) -> PlantParams:
        return dataclasses.replace(
            params,
            thermostat_start_K=params.thermostat_start_K - self.shift_K,
            thermostat_full_K=params.thermostat_full_K - self.shift_K,
        )


@dataclass(frozen=True)
class TransmissionOilWarmer(PlantEffect):
    name: ClassVar[str] = "transmission_oil_warmer"
    ua_W_per_K: float = 70.0  # plate exchanger at the heater branch's full flow
    loss_share: float = 0.03  # gearbox losses, of the power it transmits
    spin_loss_W: float = 120.0  # churning and bearing drag while the engine turns
    outer_m2: float = 0.35

    def terms(self, ctx: StepContext) -> tuple[Term, ...]:
        gearbox, water = IDX["gearbox"], IDX["heater_return"]
        flow = min(ctx.flows_kg_s["heater"] / 0.25, 1.0)
        g = self.ua_W_per_K * flow**0.7
        losses = self.loss_share * abs(ctx.wheel_power_W)
        losses += self.spin_loss_W * (ctx.engine_speed_rad_s > 0.0)
        g_air = self.outer_m2 * (9.0 + 3.0 * max(ctx.vehicle_speed_m_s * 0.12, 0.0) ** 0.8)
        return (
            Term("link", gearbox, water, g, 0.0, ""),
            Term("source", gearbox, -1, losses, 0.0, "gearbox_losses"),
            Term("boundary", gearbox, -1, g_air, ctx.underhood_K, "underhood"),
        )


PLANT_EFFECTS: dict[str, type[PlantEffect]] = {
    cls.name: cls
    for cls in (
        CabinHeater,
        EgrCooler,
        UnderhoodConvection,
        RadiatorFouling,
        EarlyThermostat,
        TransmissionOilWarmer,
    )
}
"""Effect name -> class (default sizes as documented in the module docstring)."""


def make_effects(names: list[str] | tuple[str, ...]) -> tuple[PlantEffect, ...]:
    """Effects by name, at their default sizes; ValueError naming an unknown one."""
    unknown = [n for n in names if n not in PLANT_EFFECTS]
    if unknown:
        raise ValueError(f"unknown plant effect(s) {unknown}; choose from {sorted(PLANT_EFFECTS)}")
    return tuple(PLANT_EFFECTS[n]() for n in names)
