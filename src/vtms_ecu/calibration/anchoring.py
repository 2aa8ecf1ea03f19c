"""What anchors a calibration in physics, and what a fit that leaves its anchor means.

The fuel energy is known: from the maps at the logged speed and BMEP, or from a logged fuel
flow (`fuel_mass_flow_g_s`); the brake work from the BMEP. So the heat into the walls may
move only within the uncertainty of the wall-heat share, which the vehicle file states as the
prior of `heat_input_scale` with its source; every other parameter likewise has its stated
prior (masses within their tolerance). A fitted value far outside its prior or at a bound of
its range is not a calibration but a finding: the model lacks something there, and the
report says what the value would mean. Such a parameter keeps its prior width in the
calibrated file (the fit has not earned a smaller one); the others carry the posterior.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration.fit import Prediction, is_shift
from vtms_ecu.model.uncertainty import Uncertainty

#: A fitted parameter this many prior sigmas from the file's value is a suspect.
SUSPECT_SIGMA = 3.0
#: A logged fuel energy this far from the maps' [relative] moves the heat input's anchor.
FUEL_MISMATCH = 0.05
FUEL_COLUMN = "fuel_mass_flow_g_s"

# What each parameter's departure means: (if it wants less, if it wants more).
MEANINGS: Mapping[str, tuple[str, str]] = {
    "heat_input_scale": (
        "the data want {pct} less heat than the fuel energy and wall-heat share give: something"
        " takes heat away that the model lacks (an unlogged heater, an EGR cooler), or the maps"
        " overstate the fuel",
        "the data want {pct} more heat than the fuel energy and wall-heat share give: a heat"
        " source the model lacks (retarded ignition, cold enrichment), or the maps understate"
        " the fuel",
    ),
    "htc_coolant": (
        "the metal gives its heat to the coolant {pct} more slowly: a lag the model lacks"
        " (sensor, hose) or less flow than the pump map says",
        "the metal gives its heat to the coolant {pct} faster than the jacket's film allows",
    ),
    "htc_oil": (
        "the oil takes {pct} less heat from the metal: less oil flow or splash than assumed",
        "the oil takes {pct} more heat from the metal: more piston cooling or an oil cooler"
        " the file lacks",
    ),
    "mass_shift": (
        "less of the metal warms with the coolant ({pct}): a lighter head or block than stated",
        "more of the metal warms with the coolant ({pct}) than the stated masses allow",
    ),
    "radiator_ua": (
        "the radiator rejects {pct} less heat: fouling, air bypassing the core, hot air"
        " recirculating",
        "the radiator rejects {pct} more heat than its core data: heat lost elsewhere when hot",
    ),
    "air_path": (
        "{pct} less air through the core: a blocked grille or a weaker fan",
        "{pct} more air through the core than ram and fan give",
    ),
    "ambient_loss": (
        "the engine loses {pct} less heat to the air under the hood: an encapsulation",
        "the engine loses {pct} more heat to the air under the hood: a loss the model lacks"
        " (a heater core, stronger convection)",
    ),
    "thermostat_offset_K": (
        "the thermostat opens {abs} earlier than stated: a leaking or worn element",
        "the thermostat opens {abs} later than stated",
    ),
    "split_head": (
        "the flame face takes {pct} less of the wall heat: more goes to the liner",
        "the flame face takes {pct} more of the wall heat than the split allows",
    ),
    "split_valve_bridge": (
        "the valve bridges take {pct} less of the flame face's heat",
        "the valve bridges take {pct} more of the flame face's heat: a hotter exhaust flow over"
        " them than the split allows",
    ),
    "split_speed_exponent": (
        "the flame face's share falls with speed faster than a Woschni-kind law ({abs})",
        "the flame face's share rises with speed faster than a Woschni-kind law ({abs})",
    ),
    "split_load_exponent": (
        "the flame face's share falls with load faster than a Woschni-kind law ({abs})",
        "the flame face's share rises with load faster than a Woschni-kind law ({abs})",
    ),
    "htc_valve_bridge": (
        "the valve bridges pass {pct} less heat to the coolant: a thermocouple deeper than"
        " the node, or a vapour film",
        "the valve bridges pass {pct} more heat to the coolant than their passages allow",
    ),
    "htc_head_floor": (
        "the standing jacket coolant takes {pct} less heat from the head",
        "the standing jacket coolant takes {pct} more heat from the head: convection or boiling"
        " the floor lacks",
    ),
}


@dataclass(frozen=True)
class Finding:
    """A fitted parameter the data pushed out of its prior or to a bound, and its meaning."""

    parameter: str
    value: float
    prior_sigma: float | None  # None: an effect's parameter (no prior, only bounds)
    z: float | None  # (u(theta) - u0) / sigma: how far outside its prior
    at_bound: bool
    meaning: str

    def as_dict(self) -> dict[str, Any]:
        return {
            "parameter": self.parameter,
            "value": round(self.value, 5),
            "prior_sigma": self.prior_sigma,
            "z": None if self.z is None else round(self.z, 2),
            "at_bound": self.at_bound,
            "meaning": self.meaning,
        }


def prior_z(name: str, value: float, uncertainty: Uncertainty, center: float = 0.0) -> float:
    """How many prior sigmas a base parameter lies from its prior's centre (log for a
    multiplier)."""
    u = value if is_shift(name) else math.log(max(value, 1e-9))
    return (u - center) / uncertainty.std(name)


def meaning(name: str, value: float) -> str:
    if name not in MEANINGS:
        return "the effect sits at the end of its range: it stands in for more than its physics"
    less, more = MEANINGS[name]
    start = cp.BY_NAME[name].start
    text = less if value < start else more
    pct = f"{abs(value - start) * 100:.0f} %"
    return text.format(pct=pct, abs=f"{abs(value - start):.3g}")


def findings(
    values: Mapping[str, float],
    uncertainty: Uncertainty,
    fitted: Sequence[str],
    centers: Mapping[str, float] | None = None,
) -> list[Finding]:
    """The fitted parameters beyond SUSPECT_SIGMA of their prior or at a bound, worst first."""
    out = []
    bound = set(cp.at_bound({k: v for k, v in values.items() if k in fitted}))
    for name in fitted:
        v = float(values[name])
        if name in cp.BY_NAME:
            z = prior_z(name, v, uncertainty, (centers or {}).get(name, 0.0))
            if abs(z) > SUSPECT_SIGMA or name in bound:
                out.append(Finding(name, v, uncertainty.std(name), z, name in bound,
                                   meaning(name, v)))  # fmt: skip
        elif name in bound:
            out.append(Finding(name, v, None, None, True, meaning(name, v)))
    return sorted(out, key=lambda f: -abs(f.z) if f.z is not None else -math.inf)


def energy_balance(
    preds: Sequence[Prediction], displacement_m3: float, fuel_lhv_J_per_kg: float
) -> list[dict[str, Any]]:
    """Per recording: fuel energy (maps, and logged where there is a fuel flow), brake work,
    wall heat [MJ] and the shares, as the model ran it."""
    out = []
    for p in preds:
        r = p.result
        dt = np.diff(r.time_s, prepend=r.time_s[0])
        fuel = float(np.sum(r.channels["fuel_power_W"] * dt)) / 1e6
        wall = float(np.sum(r.channels["wall_heat_W"] * dt)) / 1e6
        tr = p.recording.trace
        t = tr.time_s
        power = np.where(tr.engine_running, np.maximum(tr.bmep_Pa, 0.0), 0.0)
        power = power * displacement_m3 * tr.engine_speed_rad_s / (4.0 * math.pi)
        brake = float(np.trapezoid(power, t)) / 1e6 if t.size > 1 else 0.0
        logged = None
        flow = p.recording.signals.get(FUEL_COLUMN)
        if flow is not None and np.isfinite(flow).any():
            logged = float(np.trapezoid(np.nan_to_num(flow) * 1e-3, t)) * fuel_lhv_J_per_kg / 1e6
        out.append({
            "recording": p.recording.name,
            "fuel_maps_MJ": round(fuel, 4),
            "fuel_logged_MJ": None if logged is None else round(logged, 4),
            "brake_MJ": round(brake, 4),
            "wall_heat_MJ": round(wall, 4),
            "brake_efficiency": round(brake / fuel, 4) if fuel > 0 else None,
            "wall_heat_share": round(wall / fuel, 4) if fuel > 0 else None,
        })  # fmt: skip
    return out


def fuel_anchor(balance: Sequence[Mapping[str, Any]]) -> float | None:
    """The logged over the maps' fuel energy of the recordings that log a fuel flow, where it
    differs by more than FUEL_MISMATCH (None: nothing logged, or the maps agree)."""
    rows = [b for b in balance if b["fuel_logged_MJ"] is not None and b["fuel_maps_MJ"] > 0]
    if not rows:
        return None
    ratio = sum(b["fuel_logged_MJ"] for b in rows) / sum(b["fuel_maps_MJ"] for b in rows)
    return ratio if abs(ratio - 1.0) > FUEL_MISMATCH else None


def posterior_uncertainty(
    prior: Uncertainty,
    std: Mapping[str, float],
    correlation: Mapping[str, Mapping[str, float]],
    source: str,
    suspects: Sequence[str],
) -> dict[str, Any]:
    """The `[uncertainty]` table of a calibrated vehicle file (model/uncertainty.py's form).

    Each fitted parameter that is not a suspect carries its posterior 1-sigma with `source`
    naming the calibration, and their correlation; the rest keep their prior and its source.
    """
    params: dict[str, Any] = {}
    kept = [n for n in std if n not in suspects and math.isfinite(std[n])]
    for p in prior.priors:
        if p.name in kept:
            s = min(max(float(std[p.name]), 1e-4), p.std)
            params[p.name] = {"std": round(s, 6),
                              "source": f"{source} (prior {p.std:g}: {p.source})"}  # fmt: skip
        elif p.name in suspects:
            params[p.name] = {"std": p.std, "source": f"prior kept, the fit left it: {p.source}"}
        else:
            params[p.name] = {"std": p.std, "source": p.source}
    out: dict[str, Any] = {"parameters": params}
    if len(kept) > 1:
        c = np.array([[float(correlation[a].get(b, 0.0)) for b in kept] for a in kept])
        c = 0.5 * (c + c.T)
        vals, vecs = np.linalg.eigh(c)
        c = (vecs * np.maximum(vals, 1e-6)) @ vecs.T
        d = np.sqrt(np.diag(c))
        c = 0.999 * (c / np.outer(d, d)) + 0.001 * np.eye(len(kept))
        np.fill_diagonal(c, 1.0)
        matrix = [[round(float(x), 6) for x in row] for row in c]
        out["correlation"] = {"names": kept, "matrix": matrix}
    out["limits_K"] = {k: float(v) for k, v in prior.limits_K.items()}
    return out
