"""Parameters of the reduced thermal network, as frozen data read from a vehicle file.

The topology is fixed (the nodes below); a vehicle file gives every value. Units are SI
inside; the file may give degC, rpm, bar, kW, l or l/min where its key says so
(`sot_degC`, `speed_rpm`), converted once here.

Glossary of the nodes
---------------------
fire_deck      cylinder-head flame face (alloy) between the combustion chambers and the jacket
valve_bridge   the thin alloy webs between the exhaust valve seats: the hottest head metal
head_body      the rest of the head: camshaft carrier, ports, cover
block_liner    liners and the cast-iron block walls around them
crankcase      crankcase, bedplate, crankshaft and sump
head_jacket    coolant in the head water jacket (stagnant while the pump stands still)
block_jacket   coolant in the block water jacket
engine_outlet  coolant in the outlet housing around the thermostat and the production sensor
radiator       coolant in the radiator
bypass         coolant in the thermostat bypass and pump
heater         coolant in the cabin-heater path
oil            engine oil (sump, galleries)
"""

from __future__ import annotations

import math
from bisect import bisect_left
from dataclasses import dataclass, replace
from itertools import pairwise
from typing import Any

from vtms_ecu.errors import ConfigError
from vtms_ecu.model.fields import Table

SOLIDS = ("fire_deck", "valve_bridge", "head_body", "block_liner", "crankcase")
COOLANT = ("head_jacket", "block_jacket", "engine_outlet", "radiator", "bypass", "heater")
NODES = (*SOLIDS, *COOLANT, "oil")
NODE_INDEX = {name: i for i, name in enumerate(NODES)}
N_NODES = len(NODES)

FIRE_DECK, VALVE_BRIDGE, HEAD_BODY, BLOCK_LINER, CRANKCASE = range(5)
HEAD_JACKET, BLOCK_JACKET, ENGINE_OUTLET, RADIATOR, BYPASS, HEATER, OIL = range(5, 12)

FLOW_SOURCES = ("coolant", "oil")


@dataclass(frozen=True)
class ConvectiveLink:
    """Solid-fluid heat transfer G = floor + ref * (mdot / mdot_ref) ** exponent [W/K].

    `floor` is conduction and natural convection at zero flow; the forced part is the usual
    Nusselt ~ Re^0.8 law folded into one reference conductance at a reference flow, driven
    by the coolant pump flow or by the oil pump flow.
    """

    node_a: int
    node_b: int
    floor_W_per_K: float
    ref_W_per_K: float
    mdot_ref_kg_s: float
    exponent: float
    flow: str  # one of FLOW_SOURCES


@dataclass(frozen=True)
class PumpParams:
    kind: str  # "mechanical" or "electric"
    flow_per_speed_m3_per_rad: float  # mechanical: volume flow per engine angular speed
    max_flow_m3_s: float  # electric at 100 % duty; mechanical upper bound
    heater_share: float  # fraction of the pump flow through the heater path


@dataclass(frozen=True)
class OilPumpParams:
    flow_per_speed_m3_per_rad: float
    max_flow_m3_s: float  # relief valve


@dataclass(frozen=True)
class ThermostatParams:
    heating_temps_K: tuple[float, ...]
    heating_opening: tuple[float, ...]
    cooling_temps_K: tuple[float, ...]
    cooling_opening: tuple[float, ...]
    time_constant_s: float
    radiator_share_full_open: float  # radiator share of the main flow at full opening


@dataclass(frozen=True)
class RadiatorParams:
    ua_air_ref_W_per_K: float
    mdot_air_ref_kg_s: float
    air_exponent: float
    ua_coolant_ref_W_per_K: float
    mdot_coolant_ref_kg_s: float
    coolant_exponent: float
    face_area_m2: float
    ram_coefficient: float  # air speed through the core per vehicle speed
    natural_air_speed_m_s: float  # draught through the core with the vehicle standing


@dataclass(frozen=True)
class FanParams:
    air_speed_m_s: float  # added core air speed at 100 % duty
    switch_on_K: float  # thermostatic fan switch when no duty is commanded
    switch_off_K: float


@dataclass(frozen=True)
class HeatInputParams:
    speed_breakpoints_rad_s: tuple[float, ...]
    bmep_breakpoints_Pa: tuple[float, ...]
    fuel_power_W: tuple[tuple[float, ...], ...]  # [speed][bmep]
    wall_heat_fraction: tuple[tuple[float, ...], ...]  # [speed][bmep]
    split: tuple[tuple[int, float], ...]  # (node, share of the wall heat), shares sum to 1
    gas_temperature_K: float  # effective cycle-mean gas temperature seen by the walls
    wall_reference_K: float  # wall temperature at which the map's wall heat holds
    motoring_bmep_Pa: float  # at or below: fuel cut off, no combustion heat
    scale: float  # calibration multiplier on the wall heat
    split_law: SplitLaw | None = None  # the split's scaling with speed and load; None: fixed


#: The cycle-mean cylinder pressure at zero BMEP that the split law's load term adds to the
#: BMEP [Pa]: compression and motored expansion load the walls even without work.
SPLIT_LAW_PRESSURE_OFFSET_PA = 5.0e5


@dataclass(frozen=True)
class SplitLaw:
    """How the flame face's share of the wall heat moves with speed and load.

    The shares of the `nodes` (fire deck and valve bridges) are multiplied by
    (speed / speed_ref) ** speed_exponent * ((bmep + P0) / (bmep_ref + P0)) ** load_exponent
    and all shares renormalised, so the total wall heat stays the map's: a power law of the
    Woschni kind (h ~ p^0.8 w^0.8) for the flame face relative to the liner, which sees the
    gas late in the expansion. Exponents 0: the fixed split of the file.
    """

    nodes: tuple[int, ...]
    speed_exponent: float
    load_exponent: float
    speed_ref_rad_s: float
    bmep_ref_Pa: float


@dataclass(frozen=True)
class FrictionParams:
    fmep_coefficients_Pa: tuple[float, float, float]  # a + b*n + c*n^2, n in krpm
    reference_oil_K: float
    viscosity_exponent: float
    max_cold_factor: float
    oil_share: float  # the rest goes into the liners
    scale: float


@dataclass(frozen=True)
class FluidParams:
    density_kg_m3: float
    cp_J_per_kgK: float


@dataclass(frozen=True)
class OilParams:
    density_kg_m3: float
    cp_J_per_kgK: float
    viscosity_40C_m2_s: float
    viscosity_100C_m2_s: float
    vogel_c_K: float  # Vogel equation nu = A exp(B / (T - C))


@dataclass(frozen=True)
class ThermalParams:
    capacity_J_per_K: tuple[float, ...]  # per node, NODES order
    conduction: tuple[tuple[int, int, float], ...]
    ambient_W_per_K: tuple[float, ...]  # per node, to the under-hood/ambient air
    convection: tuple[ConvectiveLink, ...]
    coolant: FluidParams
    oil: OilParams
    pump: PumpParams
    oil_pump: OilPumpParams
    thermostat: ThermostatParams
    radiator: RadiatorParams
    fan: FanParams
    heat_input: HeatInputParams
    friction: FrictionParams
    displacement_m3: float
    air_cp_J_per_kgK: float = 1006.0
    air_density_kg_m3: float = 1.2
    effects: tuple[Any, ...] = ()  # model/effects.py records; none: the plain network

    def oil_viscosity_m2_s(self, temp_K: float) -> float:
        b, a_log, c = _vogel(self.oil)
        return math.exp(a_log + b / max(temp_K - c, 1.0))


def _vogel(oil: OilParams) -> tuple[float, float, float]:
    t40, t100, c = 313.15, 373.15, oil.vogel_c_K
    b = math.log(oil.viscosity_40C_m2_s / oil.viscosity_100C_m2_s) / (
        1 / (t40 - c) - 1 / (t100 - c)
    )
    a_log = math.log(oil.viscosity_100C_m2_s) - b / (t100 - c)
    return b, a_log, c


# Physical lower bounds of the vehicle file's positive quantities: below them a value is not
# an engine's (a 1e-300 kg node made the network infinitely stiff and a replay never end).
MIN_MASS_KG = 0.01  # a thermal node lighter than 10 g
MIN_VOLUME_L = 0.01  # a coolant volume under 10 ml
MIN_CONDUCTANCE_W_PER_K = 1e-3
MIN_MDOT_KG_S = 1e-3  # a reference flow under 1 g/s
MIN_FLOW_L_MIN = 0.1


def _node(t: Table, key: str) -> int:
    name = t.string(key)
    if name not in NODE_INDEX:
        raise ConfigError(f"{t.path(key)}: unknown node {name!r} (nodes: {', '.join(NODES)})")
    return NODE_INDEX[name]


def _curve(t: Table, prefix: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    temps = t.numbers(
        f"{prefix}_temps_degC", -40.0, 150.0, min_length=2, increasing=True, unit="degC"
    )
    opening = t.numbers(f"{prefix}_opening", 0.0, 1.0, length=len(temps))
    if any(b < a for a, b in pairwise(opening)):
        raise ConfigError(f"{t.path(prefix + '_opening')}: must not decrease with temperature")
    return temps, opening


def thermal_params_from_mapping(root: Table, displacement_m3: float) -> ThermalParams:
    """Read the thermal sections of a vehicle file (see vehicles/*.toml for the layout)."""
    coolant_t = root.table("coolant")
    coolant = FluidParams(
        density_kg_m3=coolant_t.number("density_kg_m3", 800, 1300),
        cp_J_per_kgK=coolant_t.number("cp_J_per_kgK", 1500, 4500),
    )
    volumes = coolant_t.table("volumes_l")
    oil_t = root.table("oil")
    oil = OilParams(
        density_kg_m3=oil_t.number("density_kg_m3", 700, 1000),
        cp_J_per_kgK=oil_t.number("cp_J_per_kgK", 1500, 3000),
        viscosity_40C_m2_s=oil_t.number("viscosity_40C_mm2_s", 5, 500) * 1e-6,
        viscosity_100C_m2_s=oil_t.number("viscosity_100C_mm2_s", 2, 50) * 1e-6,
        vogel_c_K=oil_t.number("vogel_c_K", 50, 250),
    )
    if oil.viscosity_40C_m2_s <= oil.viscosity_100C_m2_s:
        raise ConfigError("oil.viscosity_40C_mm2_s: must exceed viscosity_100C_mm2_s")
    capacity = [0.0] * N_NODES
    solids = root.table("solids")
    for name in SOLIDS:
        s = solids.table(name)
        capacity[NODE_INDEX[name]] = s.number("mass_kg", MIN_MASS_KG, 500) * s.number(
            "cp_J_per_kgK", 100, 2000
        )
        s.string("material")
        s.finish(ignore=("assumed", "note"))
    solids.finish()
    for name in COOLANT:
        vol_m3 = volumes.number(name, MIN_VOLUME_L, 50.0, unit="l")
        capacity[NODE_INDEX[name]] = vol_m3 * coolant.density_kg_m3 * coolant.cp_J_per_kgK
    volumes.finish(ignore=("assumed", "note"))
    coolant_t.finish(ignore=("assumed", "note", "mixture"))
    capacity[NODE_INDEX["oil"]] = (
        oil_t.number("volume_l", 0.5, 30, unit="l") * oil.density_kg_m3 * oil.cp_J_per_kgK
    )
    oil_t.finish(ignore=("assumed", "note", "grade"))

    conduction = []
    links = root.raw("conduction")
    if not isinstance(links, list) or not links:
        raise ConfigError("conduction: expected an array of tables [[conduction]]")
    for i, raw in enumerate(links):
        c = Table(raw, f"conduction[{i}]")
        a, b = _node(c, "a"), _node(c, "b")
        if a == b:
            raise ConfigError(f"conduction[{i}]: a node cannot conduct to itself")
        conduction.append((a, b, c.number("conductance_W_per_K", MIN_CONDUCTANCE_W_PER_K, 1e5)))
        c.finish(ignore=("assumed", "note"))

    amb_t = root.table("ambient_losses_W_per_K")
    ambient = tuple(amb_t.number(name, 0, 1e3, default=0.0) for name in NODES)
    amb_t.finish(ignore=("assumed", "note"))
    if sum(ambient) <= 0:
        raise ConfigError("ambient_losses_W_per_K: at least one node must lose heat to ambient")

    convection = []
    conv = root.raw("convection")
    if not isinstance(conv, list) or not conv:
        raise ConfigError("convection: expected an array of tables [[convection]]")
    for i, raw in enumerate(conv):
        c = Table(raw, f"convection[{i}]")
        convection.append(
            ConvectiveLink(
                node_a=_node(c, "solid"),
                node_b=_node(c, "fluid"),
                floor_W_per_K=c.number("floor_W_per_K", 0, 1e4),
                ref_W_per_K=c.number("ref_W_per_K", 0, 1e5),
                mdot_ref_kg_s=c.number("mdot_ref_kg_s", MIN_MDOT_KG_S, 100),
                exponent=c.number("exponent", 0, 1.5, default=0.8),
                flow=c.string("flow", FLOW_SOURCES),
            )
        )
        c.finish(ignore=("assumed", "note"))

    p = root.table("pump")
    pump = PumpParams(
        kind=p.string("kind", ("mechanical", "electric")),
        flow_per_speed_m3_per_rad=p.number("flow_at_1000rpm_l_min", 0, 500)
        * 1e-3
        / 60
        / (1000 * 2 * math.pi / 60),
        max_flow_m3_s=p.number("max_flow_l_min", MIN_FLOW_L_MIN, 1000, unit="l_min"),
        heater_share=p.number("heater_share", 0, 0.5),
    )
    p.finish(ignore=("assumed", "note"))
    op = root.table("oil_pump")
    oil_pump = OilPumpParams(
        flow_per_speed_m3_per_rad=op.number("flow_at_1000rpm_l_min", MIN_FLOW_L_MIN, 200)
        * 1e-3
        / 60
        / (1000 * 2 * math.pi / 60),
        max_flow_m3_s=op.number("max_flow_l_min", MIN_FLOW_L_MIN, 500, unit="l_min"),
    )
    op.finish(ignore=("assumed", "note"))

    th = root.table("thermostat")
    h_t, h_o = _curve(th, "heating")
    c_t, c_o = _curve(th, "cooling")
    thermostat = ThermostatParams(
        heating_temps_K=h_t,
        heating_opening=h_o,
        cooling_temps_K=c_t,
        cooling_opening=c_o,
        time_constant_s=th.number("time_constant_s", 0.1, 600),
        radiator_share_full_open=th.number("radiator_share_full_open", 0.01, 1),
    )
    th.finish(ignore=("assumed", "note"))
    # Hysteresis: at any temperature the cooling curve is at least as open as the heating one.
    for temp in (*h_t, *c_t):
        if _interp(temp, c_t, c_o) + 1e-9 < _interp(temp, h_t, h_o):
            raise ConfigError(
                "thermostat.cooling_opening: the cooling curve must lie left of the heating curve"
            )

    r = root.table("radiator")
    radiator = RadiatorParams(
        ua_air_ref_W_per_K=r.number("ua_air_ref_W_per_K", 1.0, 1e5),
        mdot_air_ref_kg_s=r.number("mdot_air_ref_kg_s", MIN_MDOT_KG_S, 20),
        air_exponent=r.number("air_exponent", 0, 1.5),
        ua_coolant_ref_W_per_K=r.number("ua_coolant_ref_W_per_K", 1.0, 1e5),
        mdot_coolant_ref_kg_s=r.number("mdot_coolant_ref_kg_s", MIN_MDOT_KG_S, 20),
        coolant_exponent=r.number("coolant_exponent", 0, 1.5),
        face_area_m2=r.number("face_area_m2", 0.01, 2),
        ram_coefficient=r.number("ram_coefficient", 0, 1),
        natural_air_speed_m_s=r.number("natural_air_speed_m_s", 0, 2),
    )
    r.finish(ignore=("assumed", "note"))
    f = root.table("fan")
    fan = FanParams(
        air_speed_m_s=f.number("air_speed_m_s", 0, 20),
        switch_on_K=f.number("switch_on_degC", 50, 130, unit="degC"),
        switch_off_K=f.number("switch_off_degC", 50, 130, unit="degC"),
    )
    f.finish(ignore=("assumed", "note"))
    if fan.switch_off_K >= fan.switch_on_K:
        raise ConfigError("fan.switch_off_degC: must be below switch_on_degC")

    return ThermalParams(
        capacity_J_per_K=tuple(capacity),
        conduction=tuple(conduction),
        ambient_W_per_K=ambient,
        convection=tuple(convection),
        coolant=coolant,
        oil=oil,
        pump=pump,
        oil_pump=oil_pump,
        thermostat=thermostat,
        radiator=radiator,
        fan=fan,
        heat_input=_heat_input(root.table("heat_input")),
        friction=_friction(root.table("friction")),
        displacement_m3=displacement_m3,
    )


def _heat_input(h: Table) -> HeatInputParams:
    speeds = h.numbers("speed_rpm", 0, 10000, min_length=2, increasing=True, unit="rpm")
    bmeps = h.numbers("bmep_bar", -5, 40, min_length=2, increasing=True, unit="bar")
    fuel_kW = h.matrix("fuel_power_kW", len(speeds), len(bmeps), 0, 2000)
    fuel = tuple(tuple(v * 1e3 for v in row) for row in fuel_kW)
    frac = h.matrix("wall_heat_fraction", len(speeds), len(bmeps), 0, 1)
    split_t = h.table("split")
    split = []
    for name in NODES:
        if split_t.has(name):
            split.append((NODE_INDEX[name], split_t.number(name, 0, 1)))
    split_t.finish(ignore=("assumed", "note"))
    total = sum(s for _, s in split)
    if not split or abs(total - 1.0) > 1e-6:
        raise ConfigError(f"heat_input.split: shares must sum to 1, got {total:.6g}")
    out = HeatInputParams(
        speed_breakpoints_rad_s=speeds,
        bmep_breakpoints_Pa=bmeps,
        fuel_power_W=fuel,
        wall_heat_fraction=frac,
        split=tuple(split),
        gas_temperature_K=h.number("gas_temperature_degC", 300, 2500, unit="degC"),
        wall_reference_K=h.number("wall_reference_degC", 0, 400, unit="degC"),
        motoring_bmep_Pa=h.number("motoring_bmep_bar", -5, 1, unit="bar"),
        scale=h.number("scale", 0, 5, default=1.0),
    )
    law_t = h.optional_table("split_law")
    if law_t is not None:
        out = replace(out, split_law=_split_law(law_t, split))
    h.finish(ignore=("assumed", "note"))
    if out.gas_temperature_K <= out.wall_reference_K + 100:
        raise ConfigError("heat_input.gas_temperature_degC: must be well above wall_reference_degC")
    return out


def _split_law(t: Table, split: list[tuple[int, float]]) -> SplitLaw:
    names = t.raw("nodes") if t.has("nodes") else ["fire_deck", "valve_bridge"]
    if not isinstance(names, list) or not names or not all(n in NODE_INDEX for n in names):
        raise ConfigError(f"{t.path('nodes')}: expected a list of node names of heat_input.split")
    nodes = tuple(NODE_INDEX[n] for n in names)
    in_split = {n for n, _ in split}
    if not set(nodes) <= in_split or set(nodes) == in_split:
        raise ConfigError(f"{t.path('nodes')}: must be some, not all, of heat_input.split's nodes")
    speed_ref = 2000.0 * math.pi / 30.0
    if t.has("speed_reference_rpm"):
        speed_ref = t.number("speed_reference_rpm", 100.0, 10000.0, unit="rpm")
    bmep_ref = 8.0e5
    if t.has("load_reference_bar"):
        bmep_ref = t.number("load_reference_bar", 1.0, 40.0, unit="bar")
    law = SplitLaw(
        nodes=nodes,
        speed_exponent=t.number("speed_exponent", -2.0, 2.0, default=0.0),
        load_exponent=t.number("load_exponent", -2.0, 2.0, default=0.0),
        speed_ref_rad_s=speed_ref,
        bmep_ref_Pa=bmep_ref,
    )
    t.finish(ignore=("assumed", "note"))
    return law


def _friction(f: Table) -> FrictionParams:
    coeffs = f.numbers("fmep_coefficients_bar", -10, 10, length=3, unit="bar")
    out = FrictionParams(
        fmep_coefficients_Pa=(coeffs[0], coeffs[1], coeffs[2]),
        reference_oil_K=f.number("reference_oil_degC", 20, 150, unit="degC"),
        viscosity_exponent=f.number("viscosity_exponent", 0, 1),
        max_cold_factor=f.number("max_cold_factor", 1, 10),
        oil_share=f.number("oil_share", 0, 1),
        scale=f.number("scale", 0, 5, default=1.0),
    )
    f.finish(ignore=("assumed", "note"))
    return out


def _interp(x: float, xs: tuple[float, ...], ys: tuple[float, ...]) -> float:
    """Piecewise-linear interpolation, clamped at both ends (scalar, no numpy overhead)."""
    if x <= xs[0]:
        return ys[0]
    if x >= xs[-1]:
        return ys[-1]
    i = bisect_left(xs, x)
    w = (x - xs[i - 1]) / (xs[i] - xs[i - 1])
    return ys[i - 1] + w * (ys[i] - ys[i - 1])


interp1 = _interp
