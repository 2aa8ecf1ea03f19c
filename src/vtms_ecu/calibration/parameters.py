"""The parameters a calibration fits (defined in model/adjust.py) and their bounds.

The definitions live with the model, since the service also carries their uncertainty through
the model; this module adds what only the calibration needs.
"""

from __future__ import annotations

from vtms_ecu.model.adjust import (
    BY_NAME,
    COOLANT_FACING,
    PARAMETERS,
    REST_MASS,
    STAGES,
    CalParameter,
    apply,
    defaults,
)
from vtms_ecu.model.effects import EFFECTS

__all__ = [
    "BY_NAME",
    "COOLANT_FACING",
    "PARAMETERS",
    "REST_MASS",
    "STAGES",
    "CalParameter",
    "apply",
    "at_bound",
    "defaults",
    "parameter_bounds",
]


def parameter_bounds(key: str) -> tuple[float, float]:
    """The bounds of a calibration parameter or of an effect's ('effect.parameter')."""
    if key in BY_NAME:
        return BY_NAME[key].lo, BY_NAME[key].hi
    effect, _, name = key.partition(".")
    par = next(p for p in EFFECTS[effect].parameters if p.name == name)
    return par.lo, par.hi


def at_bound(values: dict[str, float], rel: float = 1e-3) -> list[str]:
    """The parameters within `rel` of their range's ends."""
    out = []
    for k, v in values.items():
        lo, hi = parameter_bounds(k)
        if min(v - lo, hi - v) <= rel * (hi - lo):
            out.append(k)
    return out
