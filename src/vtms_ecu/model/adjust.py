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
    reference   the metal's lead over the coolant, fitted only on recordings with reference
                channels (head thermocouples): the wall heat's split between the flame face
                (fire deck and valve bridges) and the rest, its scaling with speed and load
                (params.SplitLaw), the valve bridges' conductance to the coolant and the head's
                conductance with the coolant standing
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from vtms_ecu.model.params import (
    BLOCK_LINER,
    CRANKCASE,
    FIRE_DECK,
    HEAD_BODY,
    HEAD_JACKET,
    NODE_INDEX,
    NODES,
    VALVE_BRIDGE,
    ConvectiveLink,
    HeatInputParams,
    SplitLaw,
    ThermalParams,
)

STAGES = ("warmup", "hot", "thermostat", "reference")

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
    CalParameter("split_head", "reference", 0.4, 2.0, 1.0, "flame face's share of the wall heat x"),
    CalParameter(
        "split_valve_bridge", "reference", 0.2, 5.0, 1.0, "valve bridges' share of the flame face x"
    ),
    CalParameter(
        "split_speed_exponent", "reference", -1.0, 1.0, 0.0, "split law's speed exponent +"
    ),
    CalParameter("split_load_exponent", "reference", -1.0, 1.0, 0.0, "split law's load exponent +"),
    CalParameter(
        "htc_valve_bridge", "reference", 0.2, 5.0, 1.0, "valve bridges' conductance to coolant x"
    ),
    CalParameter(
        "htc_head_floor", "reference", 0.2, 5.0, 1.0, "head metal-jacket conductance at no flow x"
    ),
)
BY_NAME = {p.name: p for p in PARAMETERS}


def defaults() -> dict[str, float]:
    return {p.name: p.start for p in PARAMETERS}


#: The flame face: the nodes of the wall-heat split the split law and `split_head` act on.
FLAME_FACE = ("fire_deck", "valve_bridge")
#: Head metal facing the head jacket (`htc_head_floor`).
HEAD_METAL = (FIRE_DECK, VALVE_BRIDGE, HEAD_BODY)
#: Largest share of the flame face the valve bridges may take (the fire deck keeps the rest).
MAX_BRIDGE_SHARE = 0.9


def scaled_split(shares: Mapping[str, float], head: float, bridge: float) -> dict[str, float]:
    """The wall heat's split with the flame face's share times `head` (the other nodes scaled
    to keep the sum) and the valve bridges' share of the flame face times `bridge`."""
    face = sum(shares.get(n, 0.0) for n in FLAME_FACE)
    rest = sum(v for n, v in shares.items() if n not in FLAME_FACE)
    if face <= 0.0 or (head == 1.0 and bridge == 1.0):
        return dict(shares)
    new_face = min(face * head, 0.95) if rest > 0.0 else face
    vb = min(shares.get("valve_bridge", 0.0) / face * bridge, MAX_BRIDGE_SHARE) * new_face
    out = {}
    for n, v in shares.items():
        if n == "valve_bridge":
            out[n] = vb
        elif n == "fire_deck":
            out[n] = new_face - vb
        else:
            out[n] = v * (1.0 - new_face) / rest
    return out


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
    hi = _reference(hi, v)
    conv = _head_links(conv, v)
    cond = p.conduction
    if v["htc_valve_bridge"] != 1.0:
        cond = tuple(
            (a, b, g * v["htc_valve_bridge"]) if VALVE_BRIDGE in (a, b) else (a, b, g)
            for a, b, g in cond
        )
    return dataclasses.replace(
        p,
        conduction=cond,
        convection=conv,
        capacity_J_per_K=tuple(cap),
        heat_input=hi,
        radiator=rad,
        fan=fan,
        thermostat=th,
        ambient_W_per_K=amb,
    )


def _reference(hi: HeatInputParams, v: Mapping[str, float]) -> HeatInputParams:
    """The heat input with the reference stage's split and split-law shifts applied."""
    head, bridge = v["split_head"], v["split_valve_bridge"]
    if head != 1.0 or bridge != 1.0:
        shares = scaled_split({NODES[n]: s for n, s in hi.split}, head, bridge)
        hi = dataclasses.replace(hi, split=tuple((NODE_INDEX[n], s) for n, s in shares.items()))
    da, db = v["split_speed_exponent"], v["split_load_exponent"]
    if da or db:
        law = hi.split_law or default_split_law()
        hi = dataclasses.replace(
            hi,
            split_law=dataclasses.replace(
                law, speed_exponent=law.speed_exponent + da, load_exponent=law.load_exponent + db
            ),
        )
    return hi


def default_split_law() -> SplitLaw:
    """The split law of a file without one: the flame face, exponents 0, 2000 rpm, 8 bar."""
    return SplitLaw(
        nodes=tuple(NODE_INDEX[n] for n in FLAME_FACE),
        speed_exponent=0.0,
        load_exponent=0.0,
        speed_ref_rad_s=2000.0 * math.pi / 30.0,
        bmep_ref_Pa=8.0e5,
    )


def _head_links(
    conv: tuple[ConvectiveLink, ...], v: Mapping[str, float]
) -> tuple[ConvectiveLink, ...]:
    """The valve bridges' links times `htc_valve_bridge`, the head's floors times
    `htc_head_floor`."""
    bridge, floor = v["htc_valve_bridge"], v["htc_head_floor"]
    if bridge == 1.0 and floor == 1.0:
        return conv
    out = []
    for lk in conv:
        if lk.node_b == HEAD_JACKET and lk.node_a in HEAD_METAL:
            m = bridge if lk.node_a == VALVE_BRIDGE else 1.0
            lk = dataclasses.replace(
                lk, floor_W_per_K=lk.floor_W_per_K * m * floor, ref_W_per_K=lk.ref_W_per_K * m
            )
        out.append(lk)
    return tuple(out)
