"""The plant's cells and their connections, sized from the engine's geometry.

Metal (46 cells in all with the fluids): the head along the heat path gas -> flame face ->
valve-bridge web -> jacket wall (three valve-bridge cells, the thermocouple in the middle one,
5 mm below the flame face), the fire deck (face and core), the exhaust valves, the exhaust-port
walls, the upper head; pistons, the liner in two zones, the block walls, the crankcase, the
crank train and the sump pan. Coolant: the pump volute, the oil cooler's water side, two block
jacket cells, two head-jacket main-flow cells and the head's dead zone above the exhaust side,
the outlet housing (the production sensor's place), hoses as chains of cells, four radiator
segments, the bypass, the heater branch (hoses, heater core, EGR-cooler water side) and the
degas tank. Oil: sump, the cooler's oil side, main gallery and the head's galleries. One
gearbox cell (oil and case) for the transmission-oil warmer.

Sizes: a 2.0 l four-cylinder diesel with an aluminium head (AlSi7Mg, 2680 kg/m3, 910 J/(kg K),
150 W/(m K)) and a grey-iron block (7200 kg/m3, 520 J/(kg K) at 120 degC, 50 W/(m K)); 8.3 l of
coolant, 5 l of oil (typical of the class; the head's masses follow the bridge and deck sizes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .engine import EngineGeometry
from .properties import (
    COOLANT_CP_J_PER_KGK,
    COOLANT_DENSITY_KG_M3,
    OIL_CP_J_PER_KGK,
    OIL_DENSITY_KG_M3,
    FloatArray,
)

ALU = (2680.0, 910.0, 150.0)  # density, cp, conductivity
IRON = (7200.0, 520.0, 50.0)  # grey iron at ~120 degC
STEEL_CP = 480.0

HOSE_IN_CELLS, RADIATOR_SEGMENTS, HOSE_OUT_CELLS = 4, 4, 3

METAL = (
    "vb_face", "vb_tc", "vb_root", "deck_face", "deck_core", "exhaust_valves", "port_wall",
    "head_upper", "piston", "liner_top", "liner_low", "block_wall", "crankcase", "crank_train",
    "sump_pan",
)  # fmt: skip
COOLANT = (
    "pump", "oil_cooler_water", "block_jacket_1", "block_jacket_2", "head_main_1",
    "head_main_2", "head_dead", "outlet",
    *(f"hose_in_{i}" for i in range(HOSE_IN_CELLS)),
    *(f"radiator_{i}" for i in range(RADIATOR_SEGMENTS)),
    *(f"hose_out_{i}" for i in range(HOSE_OUT_CELLS)),
    "bypass_0", "bypass_1", "heater_hose_0", "heater_hose_1", "heater_core", "egr_water",
    "heater_return", "degas",
)  # fmt: skip
OIL = ("sump_oil", "oil_cooler_oil", "gallery_oil", "head_oil")
OTHER = ("gearbox",)
NODES = (*METAL, *COOLANT, *OIL, *OTHER)
IDX = {name: i for i, name in enumerate(NODES)}
N = len(NODES)

#: Coolant volumes [l].
COOLANT_L = {
    "pump": 0.35, "oil_cooler_water": 0.15, "block_jacket_1": 0.8, "block_jacket_2": 0.8,
    "head_main_1": 0.6, "head_main_2": 0.5, "head_dead": 0.25, "outlet": 0.35,
    "hose_in": 0.15, "radiator": 0.35, "hose_out": 0.2, "bypass": 0.1, "heater_hose": 0.15,
    "heater_core": 0.25, "egr_water": 0.2, "heater_return": 0.3, "degas": 0.8,
}  # fmt: skip
OIL_L = {"sump_oil": 3.8, "oil_cooler_oil": 0.15, "gallery_oil": 0.6, "head_oil": 0.4}

#: Coolant flow paths: name -> chain of cells, first to last (each edge carries that flow).
PATHS: dict[str, tuple[str, ...]] = {
    "main": ("pump", "oil_cooler_water", "block_jacket_1", "block_jacket_2", "head_main_1",
             "head_main_2", "outlet"),
    "radiator": ("outlet", *(f"hose_in_{i}" for i in range(HOSE_IN_CELLS)),
                 *(f"radiator_{i}" for i in range(RADIATOR_SEGMENTS)),
                 *(f"hose_out_{i}" for i in range(HOSE_OUT_CELLS)), "pump"),
    "bypass": ("outlet", "bypass_0", "bypass_1", "pump"),
    "heater": ("outlet", "heater_hose_0", "heater_hose_1", "heater_core", "egr_water",
               "heater_return", "pump"),
    "degas": ("outlet", "degas", "pump"),
    # oil: sump -> cooler -> gallery; the gallery returns to the sump through the bearings and
    # through the head
    "oil": ("sump_oil", "oil_cooler_oil", "gallery_oil"),
    "oil_bearings": ("gallery_oil", "sump_oil"),
    "oil_head": ("gallery_oil", "head_oil", "sump_oil"),
}  # fmt: skip


@dataclass(frozen=True)
class FilmLink:
    """Metal cell -> coolant cell through a film: h from the passage's flow (see properties)."""

    metal: int
    fluid: int
    area_m2: float
    flow_share: float  # of the main pump flow passing this wall (0: the dead zone's own flow)
    flow_area_m2: float
    hydraulic_d_m: float
    length_m: float  # for natural convection


@dataclass(frozen=True)
class Layout:
    capacity_J_per_K: FloatArray
    conduction: tuple[tuple[int, int, float], ...]  # metal-metal, constant [W/K]
    films: tuple[FilmLink, ...]
    gas_zones: tuple[tuple[int, float, float, float], ...]  # node, area, h factor, dT_gas
    port_area_m2: float
    valve_port_area_m2: float  # exhaust valves to the port gas
    outer: tuple[tuple[int, float], ...]  # node, outer area to under-hood air [m2]
    hose_loss_W_per_K: tuple[tuple[int, float], ...]  # coolant cells losing to under-hood air


def _litres(name: str) -> float:
    for prefix in ("hose_in", "hose_out", "radiator", "bypass", "heater_hose"):
        if name.startswith(prefix + "_"):
            return COOLANT_L[prefix]
    return COOLANT_L[name]


def build_layout(geo: EngineGeometry) -> Layout:
    """Capacities, conduction and surfaces from the bore, stroke and cylinder count."""
    ncyl, bore, stroke = geo.cylinders, geo.bore_m, geo.stroke_m
    rho_al, cp_al, k_al = ALU
    _rho_fe, cp_fe, k_fe = IRON
    # Valve bridges: two exhaust-side bridges per cylinder, 6 mm wide, 0.16 bore long; cells
    # 0-3 mm (flame face), 3-7 mm (thermocouple at 5 mm) and 7-12 mm (root at the jacket).
    a_vb = ncyl * 2 * 6e-3 * 0.16 * bore
    thick = (3e-3, 4e-3, 5e-3)
    a_bore = math.pi / 4 * bore**2
    a_exh_valves = ncyl * 2 * math.pi / 4 * (0.31 * bore) ** 2
    a_deck_gas = ncyl * a_bore - a_exh_valves - a_vb
    a_deck_total = ncyl * 1.6 * bore * 1.05 * bore  # the whole head floor
    m = {
        "vb_face": rho_al * a_vb * thick[0],
        "vb_tc": rho_al * a_vb * thick[1],
        "vb_root": rho_al * a_vb * thick[2],
        "deck_face": rho_al * a_deck_gas * 4e-3,
        "deck_core": rho_al * a_deck_total * 8e-3,
        "port_wall": 0.5 * ncyl,
        "head_upper": 11.0 * ncyl / 4,
        "piston": 0.5 * ncyl,
        "liner_top": 0.38 * ncyl,
        "liner_low": 0.82 * ncyl,
        "block_wall": 6.5 * ncyl,
        "crankcase": 4.5 * ncyl,
    }
    cap = np.zeros(N)
    for name in ("vb_face", "vb_tc", "vb_root", "deck_face", "deck_core", "port_wall",
                 "head_upper", "piston"):  # fmt: skip
        cap[IDX[name]] = m[name] * cp_al
    for name in ("liner_top", "liner_low", "block_wall", "crankcase"):
        cap[IDX[name]] = m[name] * cp_fe
    cap[IDX["exhaust_valves"]] = ncyl * 2 * 0.045 * STEEL_CP
    cap[IDX["crank_train"]] = 4.2 * ncyl * STEEL_CP
    cap[IDX["sump_pan"]] = 3.0 * STEEL_CP
    for name in COOLANT:
        cap[IDX[name]] = _litres(name) * 1e-3 * COOLANT_DENSITY_KG_M3 * COOLANT_CP_J_PER_KGK
    for name, litres in OIL_L.items():
        cap[IDX[name]] = litres * 1e-3 * OIL_DENSITY_KG_M3 * OIL_CP_J_PER_KGK
    cap[IDX["gearbox"]] = 1.8e-3 * 870.0 * 2000.0 + 8.0 * cp_al  # oil + the case that warms

    def through(k: float, area: float, *half_thicknesses: float) -> float:
        return k * area / sum(half_thicknesses)

    i = IDX
    a_liner = math.pi * bore * stroke * ncyl
    # Bridge ends into the deck around it (each bridge joins the deck at both ends, half a
    # bridge length of path); the root merges into the port walls over its depth.
    n_br = ncyl * 2
    br_len = 0.16 * bore

    def ends(t: float) -> float:
        return k_al * n_br * 2 * 6e-3 * t / (br_len / 2)

    # Valve seats: contact ~6 kW/(m2 K) over a 2 mm seat while closed (70 % of the cycle), so
    # that a 700 degC exhaust valve passes ~300 W through its seat (the usual ~75 % of its heat).
    a_liner_wall = math.pi * bore * 6e-3 * ncyl  # 6 mm liner wall, axial conduction
    seat = n_br * 0.7 * 6e3 * math.pi * 0.31 * bore * 2e-3
    conduction = (
        (i["vb_face"], i["vb_tc"], through(k_al, a_vb, thick[0] / 2, thick[1] / 2)),
        (i["vb_tc"], i["vb_root"], through(k_al, a_vb, thick[1] / 2, thick[2] / 2)),
        (i["vb_face"], i["deck_face"], ends(thick[0])),
        (i["vb_tc"], i["deck_core"], ends(thick[1])),
        (i["vb_root"], i["port_wall"], k_al * n_br * 2 * 6e-3 * thick[2] / 5e-3),
        (i["deck_face"], i["deck_core"], through(k_al, a_deck_gas, 2e-3, 4e-3)),
        (i["exhaust_valves"], i["vb_face"], 0.5 * seat),
        (i["exhaust_valves"], i["deck_face"], 0.5 * seat),
        (i["exhaust_valves"], i["head_upper"], n_br * 0.1),  # stems in their guides
        (i["port_wall"], i["head_upper"], 10.0 * ncyl),
        (i["deck_core"], i["head_upper"], through(k_al, 0.1 * a_deck_total, 0.03)),
        (i["deck_core"], i["block_wall"], 1500.0 * 0.5 * a_deck_total),  # gasket, bolts
        (i["deck_core"], i["liner_top"], 1500.0 * 0.2 * a_deck_total),
        (i["piston"], i["liner_top"], 15.0 * ncyl),  # rings and skirt: ~half the piston heat
        (i["liner_top"], i["liner_low"], through(k_fe, a_liner_wall, 0.35 * stroke)),
        (i["liner_low"], i["block_wall"], 6.0 * ncyl),
        (i["block_wall"], i["crankcase"], 15.0 * ncyl),
        (i["crankcase"], i["crank_train"], 4.0 * ncyl),  # main bearing caps
        (i["crankcase"], i["sump_pan"], 8.0),
    )  # fmt: skip
    films = (
        FilmLink(i["vb_root"], i["head_main_1"], 2.0 * a_vb, 0.15, ncyl * 2 * 2.0e-5, 5e-3, 0.01),
        FilmLink(i["deck_core"], i["head_main_1"], 0.8 * a_deck_total, 1.0, 1.0e-3, 0.010, 0.05),
        FilmLink(i["port_wall"], i["head_main_2"], 0.020, 1.0, 1.4e-3, 0.012, 0.04),
        FilmLink(i["port_wall"], i["head_dead"], 0.006, 0.0, 4e-4, 0.02, 0.03),
        FilmLink(i["head_upper"], i["head_main_2"], 0.035, 0.5, 1.6e-3, 0.015, 0.05),
        FilmLink(i["head_upper"], i["head_dead"], 0.010, 0.0, 4e-4, 0.02, 0.05),
        FilmLink(i["liner_top"], i["block_jacket_1"], 0.3 * a_liner, 1.0, 1.2e-3, 0.012, 0.03),
        FilmLink(i["liner_low"], i["block_jacket_2"], 0.5 * a_liner, 1.0, 1.2e-3, 0.012, 0.06),
        FilmLink(i["block_wall"], i["block_jacket_1"], 0.05, 1.0, 1.2e-3, 0.012, 0.08),
        FilmLink(i["block_wall"], i["block_jacket_2"], 0.07, 1.0, 1.2e-3, 0.012, 0.08),
    )
    # Gas-side zones: node, exposed area, factor on the Woschni h, offset of the gas temperature.
    # The bridges between the exhaust valves are the head's hot spot (2x the mean flux); the
    # exhaust valves see the blowdown (+80 K); the lower liner is uncovered late in the stroke.
    gas_zones = (
        (i["vb_face"], a_vb, 2.0, 0.0),
        (i["deck_face"], a_deck_gas, 1.0, 0.0),
        (i["exhaust_valves"], a_exh_valves, 1.3, 80.0),
        (i["piston"], 1.25 * ncyl * a_bore, 1.1, 0.0),
        (i["liner_top"], 0.3 * a_liner, 0.9, 0.0),
        (i["liner_low"], 0.4 * a_liner, 0.5, -150.0),
    )
    port_area = ncyl * math.pi * 0.35 * bore * 0.9 * bore
    # The exhaust valves' backs and seats in the blowdown jet: 3x the port's mean coefficient.
    valve_port_area = 3.0 * a_exh_valves
    outer = (
        (i["head_upper"], 0.15),
        (i["block_wall"], 0.22),
        (i["crankcase"], 0.25),
        (i["sump_pan"], 0.25),
    )
    hoses = (
        *tuple(
            (IDX[name], 0.35)
            for name in NODES
            if name.startswith(("hose_", "bypass_", "heater_hose_", "heater_return"))
        ),
        (i["outlet"], 0.8),
        (i["degas"], 1.2),
    )
    return Layout(cap, conduction, films, gas_zones, port_area, valve_port_area, outer, hoses)
