"""The start decision: a stored state propagated over the soak and checked, or a fresh start.

Pure: the stored state (or the verdict that there is none), the wall-clock time now, the first
measured coolant and ambient temperatures and the engine's operating point in; the initial
model state and the 1-sigma uncertainty of each of its nodes out. The service does the I/O
(`store.load_for_start`), seeds the observer's covariance with that uncertainty, and publishes
each output as converged once its sigma is below its limit (`supervision.convergence`).

Four ways to start (`StartKind`):

WARM    a usable file; the network, propagated with the engine off over the elapsed wall-clock
        time toward the ambient (`model.cooldown.CoolDown`, exact), predicts an engine-outlet
        coolant temperature within `plausible_band_K` of the measured one. Every node is then
        known to the sensor's tolerance, unless the engine runs now or ran at the save
        (``supervision.engine_running`` in the file) and the state run on through the gap at
        the operating point of now (a restart of the service while driving) fits the
        measurement as well; then the start is the midpoint of the two and each node is
        uncertain by their difference (a uniform spread between them).
REINIT  a usable file whose prediction is further away than that (a block heater, a soak of
        unknown length, a clock that jumped): initialised from the measurement like a cold
        start, the gap added to the uncertainty; `RestoredStateUntrusted` until converged.
UNCHECKED  a usable file and no coolant measurement (the sensor is out or late): the propagated
        state, every node uncertain by the band, untrusted; the first plausible coolant value
        re-checks it (`recheck`).
COLD    no usable file (missing, corrupt, truncated, other version or vehicle, future-dated):
        initialised from the measured coolant and ambient temperatures (`CoolDown.soak_profile`),
        every node uncertain by the coolant's excess over ambient (a soaked engine: by the
        sensor's tolerance only).

A start while the engine runs does not know for how long it has: each metal node is put
halfway between the coolant and its steady lead over the coolant at the current operating
point, uncertain by the spread of a uniform distribution between them (lead / sqrt(12)).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from vtms_ecu.model.cooldown import CoolDown
from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.network import Inputs, Model, State
from vtms_ecu.model.observer import hot_state
from vtms_ecu.model.params import ENGINE_OUTLET, N_NODES, NODE_INDEX, SOLIDS
from vtms_ecu.persistence.fileformat import Decoded, LoadStatus, StoredState

__all__ = ["StartKind", "StartParams", "StartPlan", "plan_start", "recheck", "running_lead_K"]

_SOLIDS = [NODE_INDEX[name] for name in SOLIDS]
_SQRT12 = math.sqrt(12.0)
#: The longest gap stepped at the operating point of now (beyond it the coolant decides).
_RUN_ON_MAX_S = 600.0


class StartKind(Enum):
    WARM = "warm"
    REINIT = "reinit"
    UNCHECKED = "unchecked"  # a usable file but no coolant measurement to check it against
    COLD = "cold"


@dataclass(frozen=True)
class StartParams:
    """Thresholds of the start decision [K, s]."""

    # Beyond this gap between the predicted and the measured engine-outlet coolant the stored
    # state is not believed: several times the sensor's tolerance (+-1..2 K for an NTC at
    # 80 degC, 1 K resolution on OBD) plus what an unknown ambient during the soak can do.
    plausible_band_K: float = 5.0
    # The measured coolant temperature's own uncertainty, the least a node is uncertain by.
    sensor_tolerance_K: float = 1.0
    # Without an ambient (or a coolant) measurement a node may be anywhere from cold to hot.
    unknown_K: float = 50.0
    # The metal's steady lead over the coolant is that of this long at the operating point
    # (several of the head's time constants at load).
    lead_soak_s: float = 300.0


@dataclass(frozen=True)
class StartPlan:
    """The initial state, the 1-sigma of each node [K] and the heat bias to start with."""

    kind: StartKind
    state: State
    reason: str
    std_K: tuple[float, ...]  # per node, in the order of model.params.NODES
    elapsed_s: float | None = None  # the soak, when a file told it
    predicted_coolant_K: float | None = None  # engine outlet after propagating the file
    measured_coolant_K: float | None = None
    temp_ambient_K: float | None = None  # the ambient the soak relaxed to
    file_rejected: bool = False  # a cold start because the file was there but unusable
    heat_bias: float = 0.0  # the observer's learned wall-heat error, from the file

    @property
    def untrusted(self) -> bool:
        """A stored state existed but was rejected, contradicted the measurement or could not
        be checked: published as RestoredStateUntrusted until every output has converged."""
        return self.file_rejected or self.kind in (StartKind.REINIT, StartKind.UNCHECKED)

    @property
    def uncertainty_K(self) -> float:
        """The largest initial 1-sigma of any node."""
        return max(self.std_K)

    def log_line(self) -> str:
        parts = [f"start: {self.kind.value}"]
        if self.elapsed_s is not None:
            parts.append(f"soak {_duration(self.elapsed_s)}")
        if self.predicted_coolant_K is not None:
            parts.append(f"predicted coolant {self.predicted_coolant_K - 273.15:.1f} degC")
        if self.measured_coolant_K is not None:
            parts.append(f"measured {self.measured_coolant_K - 273.15:.1f} degC")
        if self.temp_ambient_K is not None:
            parts.append(f"ambient {self.temp_ambient_K - 273.15:.1f} degC")
        parts.append(f"sigma up to {self.uncertainty_K:.1f} K")
        return ", ".join(parts) + f" ({self.reason})"


def plan_start(
    cooldown: CoolDown,
    decoded: Decoded | None,
    now_wall_ns: int,
    temp_coolant_K: float | None,
    temp_ambient_K: float | None,
    params: StartParams | None = None,
    running: Inputs | None = None,
) -> StartPlan:
    """Choose the initial state. Inputs that are missing (None, or not finite) are not used:
    without a coolant measurement a stored state is taken unchecked (and untrusted), without
    an ambient the one stored with the state, or the coolant temperature, stands in.
    ``running``: the measured operating point when the engine runs now (None otherwise)."""
    p = params or StartParams()
    coolant = _finite(temp_coolant_K)
    ambient = _finite(temp_ambient_K)
    if running is not None and not running.engine_running:
        running = None
    stored = decoded.stored if decoded is not None and decoded.status.usable else None
    if stored is None:
        why = decoded.status.value if decoded is not None else "no state file configured"
        plan = _fresh(cooldown, StartKind.COLD, why, coolant, ambient, p, running)
        rejected = decoded is not None and decoded.status is not LoadStatus.MISSING
        return dataclasses.replace(plan, file_rejected=rejected)
    # The heat bias is the model's error on this engine: not carried over a recalibration.
    bias = stored.heat_bias if decoded is not None and decoded.status is LoadStatus.OK else 0.0

    elapsed_s = max(stored.age_s(now_wall_ns), 0.0)  # within the future tolerance: now
    soak_ambient = _soak_ambient(stored, ambient)
    predicted = cooldown.propagate(stored.state, elapsed_s, soak_ambient)
    predicted_out = float(predicted.temps_K[ENGINE_OUTLET])

    def restored(kind: StartKind, reason: str, state: State, std: FloatArray) -> StartPlan:
        return StartPlan(
            kind, state, reason, _tuple(std), elapsed_s, predicted_out, coolant, soak_ambient,
            heat_bias=bias,
        )  # fmt: skip

    # The engine may have run on through the gap (the service restarted while driving) if
    # it ran at the save or runs now; then the state as saved is a second hypothesis.
    may_have_run = running is not None or stored.supervision.get("engine_running") is True
    ran_on_state = _run_on(cooldown.model, stored.state, running, elapsed_s)
    if coolant is None:
        # No evidence either way: the stored state is the best guess, but it is not checked.
        state, std = _ran_on(predicted, ran_on_state, may_have_run, p.plausible_band_K)
        return restored(
            StartKind.UNCHECKED, "no coolant measurement to check it against", state, std
        )
    gap = coolant - predicted_out
    if abs(gap) <= p.plausible_band_K:
        held_gap = abs(coolant - float(ran_on_state.temps_K[ENGINE_OUTLET]))
        ran_on = may_have_run and held_gap <= p.plausible_band_K
        state, std = _ran_on(predicted, ran_on_state, ran_on, p.sensor_tolerance_K)
        why = f"prediction within {abs(gap):.1f} K of the measurement"
        if ran_on:
            why += "; the engine may have run on: halfway to running on through the gap"
        return restored(StartKind.WARM, why, state, std)
    cause = "warmer" if gap > 0 else "colder"
    hint = " (block heater?)" if gap > 0 else " (longer soak than the clock says?)"
    fresh = _fresh(
        cooldown,
        StartKind.REINIT,
        f"measured coolant {abs(gap):.1f} K {cause} than the cool-down allows{hint}",
        coolant,
        ambient if ambient is not None else soak_ambient,
        p,
        running,
        extra_uncertainty_K=abs(gap),
    )
    return dataclasses.replace(
        fresh, elapsed_s=elapsed_s, predicted_coolant_K=predicted_out, heat_bias=bias
    )


def recheck(
    cooldown: CoolDown,
    plan: StartPlan,
    state: State,
    temp_coolant_K: float,
    temp_ambient_K: float | None,
    params: StartParams | None = None,
    running: Inputs | None = None,
) -> StartPlan:
    """An unchecked start meets its first plausible coolant value: the running ``state``
    within the band of it is confirmed (kind WARM, the state and covariance kept), otherwise
    re-initialised from the measurement (REINIT, like `plan_start`)."""
    p = params or StartParams()
    model_out = float(state.temps_K[ENGINE_OUTLET])
    gap = temp_coolant_K - model_out
    common = {
        "elapsed_s": plan.elapsed_s,
        "predicted_coolant_K": model_out,
        "heat_bias": plan.heat_bias,
    }
    if abs(gap) <= p.plausible_band_K:
        return dataclasses.replace(
            plan,
            kind=StartKind.WARM,
            state=state,
            reason=f"re-checked: the model within {abs(gap):.1f} K of the late coolant value",
            measured_coolant_K=temp_coolant_K,
            **common,  # type: ignore[arg-type]
        )
    ambient = _finite(temp_ambient_K)
    if running is not None and not running.engine_running:
        running = None
    fresh = _fresh(
        cooldown,
        StartKind.REINIT,
        f"re-checked: the late coolant value is {abs(gap):.1f} K from the model",
        temp_coolant_K,
        ambient if ambient is not None else plan.temp_ambient_K,
        p,
        running,
        extra_uncertainty_K=abs(gap),
    )
    return dataclasses.replace(fresh, **common)  # type: ignore[arg-type]


def running_lead_K(model: Model, temp_K: float, inputs: Inputs, soak_s: float) -> FloatArray:
    """Each node's steady lead over the engine-outlet coolant at ``inputs`` [K] (>= 0)."""
    hot = hot_state(model, temp_K, inputs, soak_s)
    lead: FloatArray = np.maximum(hot.temps_K - temp_K, 0.0)
    return lead


def _run_on(model: Model, saved: State, running: Inputs | None, elapsed_s: float) -> State:
    """The state had the engine run on through the gap: stepped at the operating point of
    now (the best guess of the gap's), or the state as saved when the engine stands now."""
    if running is None or elapsed_s <= 0.0:
        return saved
    span = min(elapsed_s, _RUN_ON_MAX_S)
    steps = max(1, math.ceil(span))
    state = saved
    for _ in range(steps):
        state, _ = model.step(state, running, span / steps)
    return state


def _ran_on(
    predicted: State, saved: State, ran_on: bool, base_std_K: float
) -> tuple[State, FloatArray]:
    """The propagated state, or (``ran_on``: the engine may have run on through the gap)
    halfway to the state had it run on; each node uncertain by the spread between the two."""
    if not ran_on:
        return predicted, np.full(N_NODES, base_std_K)
    a, b = predicted.temps_K, saved.temps_K
    temps = 0.5 * (a + b)
    std = np.abs(b - a) / _SQRT12 + base_std_K
    pellet = 0.5 * (predicted.pellet_K + saved.pellet_K)
    opening = 0.5 * (predicted.opening + saved.opening)
    return State.from_temps(temps, pellet, opening, saved.fan_on), std


def _fresh(
    cooldown: CoolDown,
    kind: StartKind,
    reason: str,
    coolant: float | None,
    ambient: float | None,
    p: StartParams,
    running: Inputs | None,
    extra_uncertainty_K: float = 0.0,
) -> StartPlan:
    if coolant is None and ambient is None:
        # Nothing measured at all (the service does not start so): a soaked engine at a
        # mild ambient, every node unknown.
        temp = 293.15
        return StartPlan(
            kind,
            State.uniform(temp),
            reason + "; nothing measured",
            _tuple(np.full(N_NODES, p.unknown_K)),
        )
    coolant_K = coolant if coolant is not None else ambient
    ambient_K = ambient if ambient is not None else coolant_K
    assert coolant_K is not None and ambient_K is not None
    state = cooldown.soak_profile(coolant_K, ambient_K)
    if coolant is None or ambient is None:
        sigma = p.unknown_K  # the engine may be anywhere between cold and hot
    else:
        sigma = abs(coolant_K - ambient_K) + p.sensor_tolerance_K
    std = np.full(N_NODES, max(sigma, extra_uncertainty_K + p.sensor_tolerance_K))
    if coolant is not None:
        std[ENGINE_OUTLET] = p.sensor_tolerance_K
    if running is not None:
        lead = running_lead_K(cooldown.model, coolant_K, running, p.lead_soak_s)[_SOLIDS]
        temps = state.temps_K.copy()
        temps[_SOLIDS] = coolant_K + 0.5 * lead
        std[_SOLIDS] = lead / _SQRT12 + p.sensor_tolerance_K
        state = State.from_temps(temps, state.pellet_K, state.opening, state.fan_on)
        reason += "; the engine runs: the metal halfway to its lead at this operating point"
    return StartPlan(
        kind, state, reason, _tuple(std), measured_coolant_K=coolant, temp_ambient_K=ambient_K
    )


def _tuple(x: FloatArray) -> tuple[float, ...]:
    return tuple(float(v) for v in x)


def _soak_ambient(stored: StoredState, ambient: float | None) -> float:
    # The ambient over the soak is known only at its ends: their mean is the best constant.
    if ambient is None:
        return stored.temp_ambient_K
    return 0.5 * (stored.temp_ambient_K + ambient)


def _finite(x: float | None) -> float | None:
    return x if x is not None and math.isfinite(x) else None


def _duration(s: float) -> str:
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    return f"{s / 3600:.1f} h"
