"""How well a vehicle file knows its own parameters, and how much doubt a published value may carry.

A vehicle file's `[uncertainty]` section gives the 1-sigma of each adjustable parameter
(model/adjust.py; a multiplier's sigma is relative, 0.15 = 15 %, a shift's is in its unit) with
the source of that figure, optionally their correlation (a calibrated file carries the fit's
posterior), and per published virtual temperature the sigma above which it is only Degraded:

    [uncertainty.parameters.heat_input_scale]
    std = 0.15
    source = "fuel energy from the maps; wall-heat share of the Woschni kind, +-15 %"

    [uncertainty.correlation]   # optional: names in any order, symmetric, unit diagonal
    names = ["heat_input_scale", "htc_coolant"]
    matrix = [[1.0, -0.4], [-0.4, 1.0]]

    [uncertainty.limits_K]
    valve_bridge = 10.0

    [uncertainty.structure.valve_bridge]   # optional, per output: what no parameter explains
    std_K = 1.0            # a constant part [K]
    lead_fraction = 0.25   # a part proportional to a lead over the engine-out coolant ...
    lead_of = "valve_bridge"   # ... of this output's node (default: the output's own)
    lag_s = 10.0           # a part lag_s * |dT/dt| (the output's rate, 10 s mean): dynamics
    innovation_fraction = 0.0  # a part of the rms innovation (30 s): the model off its sensor
    source = "independent plant, tuning routes: ..."

The structure term is the model-structure error left when every parameter is right (a heat
path the network lumps, a gas-side law it does not have, a sensor lag it does not model):

    sigma_struct^2 = std_K^2 + (lead_fraction * |T_lead_of - T_engine_out|)^2 + (lag_s * |dT/dt|)^2
                   + (innovation_fraction * rms innovation)^2

it adds to the observer's and the parameters' variance (docs/sigma.md). A file without the
section (or without a parameter or an output) gets the defaults below, each with its source;
the section is validated like every other, and an unknown key names itself.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from vtms_ecu.errors import ConfigError
from vtms_ecu.model.adjust import BY_NAME, PARAMETERS
from vtms_ecu.model.fields import Table
from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.params import ENGINE_OUTLET, HEAD_JACKET, OIL, VALVE_BRIDGE

__all__ = [
    "DEFAULT_LIMITS_K",
    "DEFAULT_PRIORS",
    "DEFAULT_STRUCTURE",
    "OUTPUTS",
    "OUTPUT_NODES",
    "ParameterPrior",
    "StructureError",
    "Uncertainty",
    "uncertainty_from_table",
]

#: The published virtual temperatures that carry a sigma (the qualifier names' stems).
OUTPUTS = ("stagnant_coolant", "valve_bridge", "coolant_engine_out_model", "oil")
#: The model node of each output, OUTPUTS order.
OUTPUT_NODES = (HEAD_JACKET, VALVE_BRIDGE, ENGINE_OUTLET, OIL)


@dataclass(frozen=True)
class ParameterPrior:
    """The 1-sigma of one adjustable parameter around the file's value, and where it comes from."""

    name: str
    std: float
    source: str


_DEFAULT_SOURCE = "default prior of an uncalibrated vehicle file"
#: 1-sigma of each adjustable parameter for a file that does not state its own.
DEFAULT_PRIORS: Mapping[str, float] = {
    "heat_input_scale": 0.15,
    "htc_coolant": 0.30,
    "htc_oil": 0.30,
    "mass_shift": 0.10,
    "radiator_ua": 0.20,
    "air_path": 0.25,
    "ambient_loss": 0.50,
    "thermostat_offset_K": 2.0,
    "split_head": 0.20,
    "split_valve_bridge": 0.35,
    "split_speed_exponent": 0.25,
    "split_load_exponent": 0.25,
    "htc_valve_bridge": 0.35,
    "htc_head_floor": 0.50,
}
#: The sigma [K] above which a published virtual temperature is Degraded.
DEFAULT_LIMITS_K: Mapping[str, float] = {
    "stagnant_coolant": 2.5,
    "valve_bridge": 10.0,
    "coolant_engine_out_model": 1.5,
    "oil": 4.0,
}


@dataclass(frozen=True)
class StructureError:
    """The model-structure error of one output (see the module docstring for the formula).

    ``lead_of`` names the output whose node's lead over the engine-out coolant the
    ``lead_fraction`` applies to (the heat through the head for the coolant-side outputs).
    """

    output: str
    std_K: float
    lead_fraction: float
    source: str
    lead_of: str = ""  # "": the output's own node
    lag_s: float = 0.0
    innovation_fraction: float = 0.0

    @property
    def lead_output(self) -> str:
        return self.lead_of or self.output


#: Unmodelled heat into the coolant, 1-sigma as a fraction of the wall heat, for a file that
#: states none.
_DEFAULT_COOLANT_HEAT = ParameterPrior(
    "coolant_heat", 0.15, "default: heat exchangers on the coolant the file does not declare"
)
_DEFAULT_STRUCTURE_SOURCE = (
    "default: the model-structure error measured for the reference vehicle against the "
    "independent plant (docs/sigma.md)"
)
#: (std_K, lead_fraction, lead_of, lag_s, innovation_fraction) of each output for a file that
#: states none: those measured for the reference vehicle with DEFAULT_PRIORS (docs/sigma.md).
DEFAULT_STRUCTURE: Mapping[str, tuple[float, float, str, float, float]] = {
    "stagnant_coolant": (0.0, 0.03, "valve_bridge", 0.0, 5.0),
    "valve_bridge": (0.0, 0.0, "valve_bridge", 0.0, 0.0),
    "coolant_engine_out_model": (0.0, 0.05, "valve_bridge", 0.0, 3.0),
    "oil": (2.0, 0.0, "oil", 10.0, 2.0),
}


def _default_structure() -> tuple[StructureError, ...]:
    out = []
    for name in OUTPUTS:
        std_K, fraction, lead_of, lag_s, innovation = DEFAULT_STRUCTURE[name]
        out.append(
            StructureError(
                name, std_K, fraction, _DEFAULT_STRUCTURE_SOURCE, lead_of, lag_s, innovation
            )
        )
    return tuple(out)


@dataclass(frozen=True)
class Uncertainty:
    """Parameter priors (PARAMETERS order), their correlation, the per-output sigma limits and
    the per-output structure error (OUTPUTS order)."""

    priors: tuple[ParameterPrior, ...]
    correlation: tuple[tuple[float, ...], ...]  # over `priors`, symmetric, unit diagonal
    limits_K: Mapping[str, float]
    structure: tuple[StructureError, ...] = field(default_factory=_default_structure)
    coolant_heat: ParameterPrior = field(default_factory=lambda: _DEFAULT_COOLANT_HEAT)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.priors)

    def std(self, name: str) -> float:
        for p in self.priors:
            if p.name == name:
                return p.std
        raise KeyError(name)

    def covariance(self) -> FloatArray:
        """Covariance of the parameters, `names` order (multipliers relative, shifts in units)."""
        s = np.array([p.std for p in self.priors], dtype=np.float64)
        cov: FloatArray = np.asarray(self.correlation, dtype=np.float64) * np.outer(s, s)
        return cov

    @classmethod
    def default(cls) -> Uncertainty:
        return uncertainty_from_table(None)


def uncertainty_from_table(t: Table | None) -> Uncertainty:
    """Read a vehicle file's `[uncertainty]` table (None: every default)."""
    par_t = t.optional_table("parameters") if t is not None else None
    priors = []
    for p in PARAMETERS:
        std, source = DEFAULT_PRIORS[p.name], _DEFAULT_SOURCE
        entry = par_t.optional_table(p.name) if par_t is not None else None
        if entry is not None:
            std = entry.number("std", 0.0, (p.hi - p.lo))
            source = entry.string("source")
            entry.finish(ignore=("note",))
        priors.append(ParameterPrior(p.name, std, source))
    if par_t is not None:
        par_t.finish()
    n = len(priors)
    corr = np.eye(n)
    corr_t = t.optional_table("correlation") if t is not None else None
    if corr_t is not None:
        raw_names = corr_t.raw("names")
        if not isinstance(raw_names, list) or not all(isinstance(x, str) for x in raw_names):
            raise ConfigError(f"{corr_t.path('names')}: expected a list of parameter names")
        for name in raw_names:
            if name not in BY_NAME:
                raise ConfigError(f"{corr_t.path('names')}: unknown parameter {name!r}")
        if len(set(raw_names)) != len(raw_names):
            raise ConfigError(f"{corr_t.path('names')}: a parameter is named twice")
        m = np.array(corr_t.matrix("matrix", len(raw_names), len(raw_names), -1.0, 1.0))
        if not np.allclose(m, m.T, atol=1e-9) or not np.allclose(np.diag(m), 1.0, atol=1e-9):
            raise ConfigError(f"{corr_t.path('matrix')}: must be symmetric with a unit diagonal")
        if np.linalg.eigvalsh(0.5 * (m + m.T)).min() < -1e-9:
            raise ConfigError(f"{corr_t.path('matrix')}: not positive semi-definite")
        index = [next(i for i, p in enumerate(priors) if p.name == name) for name in raw_names]
        corr[np.ix_(index, index)] = m
        corr_t.finish(ignore=("note",))
    limits = dict(DEFAULT_LIMITS_K)
    lim_t = t.optional_table("limits_K") if t is not None else None
    if lim_t is not None:
        for name in OUTPUTS:
            limits[name] = lim_t.number(name, 0.0, 500.0, default=limits[name], lo_open=True)
        lim_t.finish(ignore=("note",))
    structure = []
    st_t = t.optional_table("structure") if t is not None else None
    for name in OUTPUTS:
        std_K, fraction, lead_of, lag_s, innovation = DEFAULT_STRUCTURE[name]
        source = _DEFAULT_STRUCTURE_SOURCE
        entry = st_t.optional_table(name) if st_t is not None else None
        if entry is not None:
            std_K = entry.number("std_K", 0.0, 100.0)
            fraction = entry.number("lead_fraction", 0.0, 2.0, default=0.0)
            lead_of = entry.string("lead_of", OUTPUTS, default=name)
            lag_s = entry.number("lag_s", 0.0, 600.0, default=0.0)
            innovation = entry.number("innovation_fraction", 0.0, 10.0, default=0.0)
            source = entry.string("source")
            entry.finish(ignore=("note",))
        structure.append(StructureError(name, std_K, fraction, source, lead_of, lag_s, innovation))
    if st_t is not None:
        st_t.finish()
    coolant_heat = _DEFAULT_COOLANT_HEAT
    ch_t = t.optional_table("coolant_heat") if t is not None else None
    if ch_t is not None:
        coolant_heat = ParameterPrior(
            "coolant_heat", ch_t.number("std", 0.0, 2.0), ch_t.string("source")
        )
        ch_t.finish(ignore=("note",))
    if t is not None:
        t.finish(ignore=("note",))
    return Uncertainty(
        priors=tuple(priors),
        correlation=tuple(tuple(float(x) for x in row) for row in corr),
        limits_K=limits,
        structure=tuple(structure),
        coolant_heat=coolant_heat,
    )
