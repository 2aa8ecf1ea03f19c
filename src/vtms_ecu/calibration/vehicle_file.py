"""Write a calibrated vehicle file: the input file's values with the fit folded in.

The fitted multipliers and shifts are applied to the keys of the vehicle file they act on,
the added effects become `[[effects]]` tables, and the result is written as TOML that
`load_vehicle` (and so `simulate` and the daemon) reads. Comments of the input file are not
kept; a header says where the file came from.
"""

from __future__ import annotations

import copy
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from vtms_ecu.calibration import parameters as cp
from vtms_ecu.model import adjust
from vtms_ecu.model.effects import Effect, effect_table
from vtms_ecu.model.params import NODES, SOLIDS

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib


def read_mapping(path: Path) -> dict[str, Any]:
    return tomllib.loads(path.read_text(encoding="utf-8"))


def solid_cp(data: Mapping[str, Any]) -> tuple[float, ...]:
    """cp per solid from a vehicle file's mapping (SOLIDS order)."""
    return tuple(float(data["solids"][n]["cp_J_per_kgK"]) for n in SOLIDS)


def calibrated_mapping(
    data: Mapping[str, Any],
    values: Mapping[str, float],
    effects: Sequence[Effect],
    uncertainty: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The vehicle file's mapping with the fit folded in; `uncertainty` replaces its
    `[uncertainty]` section (the posterior, `anchoring.posterior_uncertainty`)."""
    v = {**cp.defaults(), **{k: x for k, x in values.items() if k in cp.BY_NAME}}
    out = copy.deepcopy(dict(data))
    hi = out["heat_input"]
    hi["scale"] = float(hi.get("scale", 1.0)) * v["heat_input_scale"]
    for link in out["convection"]:
        m = v["htc_coolant"] if link["flow"] == "coolant" else v["htc_oil"]
        link["floor_W_per_K"] = float(link["floor_W_per_K"]) * m
        link["ref_W_per_K"] = float(link["ref_W_per_K"]) * m
    shift = v["mass_shift"]
    solids = out["solids"]
    moved = 0.0
    for i in cp.COOLANT_FACING:
        s = solids[SOLIDS[i]]
        moved += float(s["mass_kg"]) * shift
        s["mass_kg"] = float(s["mass_kg"]) * (1.0 + shift)
    rest = solids[SOLIDS[cp.REST_MASS]]
    rest["mass_kg"] = max(float(rest["mass_kg"]) - moved, 0.05 * float(rest["mass_kg"]))
    rad = out["radiator"]
    for k in ("ua_air_ref_W_per_K", "ua_coolant_ref_W_per_K"):
        rad[k] = float(rad[k]) * v["radiator_ua"]
    for k in ("ram_coefficient", "natural_air_speed_m_s"):
        rad[k] = float(rad[k]) * v["air_path"]
    out["fan"]["air_speed_m_s"] = float(out["fan"]["air_speed_m_s"]) * v["air_path"]
    th = out["thermostat"]
    for k in ("heating_temps_degC", "cooling_temps_degC"):
        th[k] = [float(t) + v["thermostat_offset_K"] for t in th[k]]
    amb = out["ambient_losses_W_per_K"]
    for k in list(amb):
        if k in NODES:
            amb[k] = float(amb[k]) * v["ambient_loss"]
    _fold_reference(out, v)
    out["effects"] = [effect_table(e) for e in effects]
    if uncertainty is not None:
        out["uncertainty"] = dict(uncertainty)
    return out


def _fold_reference(out: dict[str, Any], v: Mapping[str, float]) -> None:
    """The reference stage's parameters folded into the split, its law and the head's links
    (as `adjust.apply` does to the model's parameters)."""
    split = out["heat_input"]["split"]
    shares = {k: float(x) for k, x in split.items() if k in NODES}
    split.update(adjust.scaled_split(shares, v["split_head"], v["split_valve_bridge"]))
    da, db = v["split_speed_exponent"], v["split_load_exponent"]
    if da or db:
        law = out["heat_input"].setdefault(
            "split_law", {"nodes": list(adjust.FLAME_FACE), "speed_reference_rpm": 2000.0,
                          "load_reference_bar": 8.0}
        )  # fmt: skip
        law["speed_exponent"] = float(law.get("speed_exponent", 0.0)) + da
        law["load_exponent"] = float(law.get("load_exponent", 0.0)) + db
    head = {NODES[i] for i in adjust.HEAD_METAL}
    bridge, floor = v["htc_valve_bridge"], v["htc_head_floor"]
    for link in out["convection"]:
        if link["fluid"] == "head_jacket" and link["solid"] in head:
            m = bridge if link["solid"] == "valve_bridge" else 1.0
            link["floor_W_per_K"] = float(link["floor_W_per_K"]) * m * floor
            link["ref_W_per_K"] = float(link["ref_W_per_K"]) * m
    for c in out["conduction"]:
        if "valve_bridge" in (c["a"], c["b"]):
            c["conductance_W_per_K"] = float(c["conductance_W_per_K"]) * bridge


def write_vehicle(
    path: Path,
    data: Mapping[str, Any],
    values: Mapping[str, float],
    effects: Sequence[Effect],
    header: str,
    uncertainty: Mapping[str, Any] | None = None,
) -> None:
    mapping = calibrated_mapping(data, values, effects, uncertainty)
    lines = [f"# {line}" for line in header.splitlines()]
    path.write_text("\n".join(lines) + "\n\n" + dumps(mapping), encoding="utf-8")


# --- a small TOML writer for the vehicle-file subset: tables, arrays of tables, scalars ---


def dumps(data: Mapping[str, Any]) -> str:
    out: list[str] = []
    _table(out, data, ())
    return "\n".join(out).lstrip("\n") + "\n"


def _table(out: list[str], data: Mapping[str, Any], path: tuple[str, ...]) -> None:
    scalars = [(k, v) for k, v in data.items() if not _is_table(v) and not _is_table_array(v)]
    for k, v in scalars:
        out.append(f"{_key(k)} = {_value(v)}")
    for k, v in data.items():
        if _is_table(v):
            out.append("")
            out.append(f"[{'.'.join(_key(p) for p in (*path, k))}]")
            _table(out, v, (*path, k))
        elif _is_table_array(v):
            for item in v:
                out.append("")
                out.append(f"[[{'.'.join(_key(p) for p in (*path, k))}]]")
                _table(out, item, (*path, k))


def _is_table(v: object) -> bool:
    return isinstance(v, Mapping)


def _is_table_array(v: object) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, Mapping) for x in v)


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else _string(k)


def _string(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot write {v!r} to a vehicle file")
        return repr(round(v, 10))
    if isinstance(v, str):
        return _string(v)
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to a vehicle file")
