"""The start decision: a stored state propagated over the soak and checked, or a fresh start.

Pure: the stored state (or the verdict that there is none), the wall-clock time now and the
first measured coolant and ambient temperatures in; the initial model state and how far to
trust it out. The service does the I/O (`store.load_for_start`) and the publishing.

Three ways to start (`StartKind`):

WARM    a usable file; the network, propagated with the engine off over the elapsed wall-clock
        time toward the ambient (`model.cooldown.CoolDown`, exact), predicts an engine-outlet
        coolant temperature within `plausible_band_K` of the measured one. The propagated state
        is used as it is; the qualifiers become 0 as soon as supervision allows.
REINIT  a usable file whose prediction is further away than that (a block heater, a soak of
        unknown length, a clock that jumped): re-initialised from the measurement like a cold
        start; `RestoredStateUntrusted` and qualifier 1 until the model has converged.
UNCHECKED  a usable file and no coolant measurement (the sensor is out): the propagated
        state, untrusted (qualifier 1) until converged.
COLD    no usable file (missing, corrupt, truncated, other version or vehicle, future-dated):
        initialised from the measured coolant and ambient temperatures (`CoolDown.soak_profile`),
        ServiceMode INIT until the model has converged.

Convergence is measured, not assumed. `Convergence` carries the initial error through the
network's own dynamics: a second copy of the network, started from the initial state displaced
by its uncertainty (every unmeasured node by the excess of the measured coolant over ambient,
or the gap between prediction and measurement, whichever is larger; the measured node by the
sensor's tolerance), is stepped with the same inputs and re-synchronised to the real one's
thermostat and fan before each step, so that the difference of the two is the initial error
propagated by the step's (linear) network. The part of that error the coolant sensor sees -
the error of the engine outlet, which the supervision's observer and rationality check deal
with - is subtracted; what is left is the error of the published nodes that no measurement
can reveal. The start is complete when it is within `converged_K`: seconds with the pump
running (the coolant mixes and the metal follows it), never at a standstill with no flow
(the stagnant coolant and the valve bridge remain unknown). A start from a soaked engine
(coolant at ambient) has nothing to forget and is complete at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from vtms_ecu.model.cooldown import CoolDown
from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.network import Inputs, Model, State
from vtms_ecu.model.params import ENGINE_OUTLET, HEAD_JACKET, OIL, VALVE_BRIDGE
from vtms_ecu.persistence.fileformat import Decoded, StoredState

__all__ = ["Convergence", "StartKind", "StartParams", "StartPlan", "plan_start"]

#: The nodes behind the published virtual temperatures.
PUBLISHED_NODES = (HEAD_JACKET, VALVE_BRIDGE, ENGINE_OUTLET, OIL)


class StartKind(Enum):
    WARM = "warm"
    REINIT = "reinit"
    UNCHECKED = "unchecked"  # a usable file but no coolant measurement to check it against
    COLD = "cold"


@dataclass(frozen=True)
class StartParams:
    """Thresholds of the start decision [K]."""

    # Beyond this gap between the predicted and the measured engine-outlet coolant the stored
    # state is not believed: several times the sensor's tolerance (+-1..2 K for an NTC at
    # 80 degC, 1 K resolution on OBD) plus what an unknown ambient during the soak can do.
    plausible_band_K: float = 5.0
    # The start is complete when an initial error of the size below has decayed to this on
    # every published node: well inside the qualifier-0 accuracy a user expects.
    converged_K: float = 1.0
    # The measured coolant temperature's own uncertainty, the least a node is uncertain by.
    sensor_tolerance_K: float = 1.0


@dataclass(frozen=True)
class StartPlan:
    """The initial state and how far to trust it."""

    kind: StartKind
    state: State
    reason: str
    uncertainty_K: float  # the initial error assumed for every unmeasured node
    elapsed_s: float | None = None  # the soak, when a file told it
    predicted_coolant_K: float | None = None  # engine outlet after propagating the file
    measured_coolant_K: float | None = None
    temp_ambient_K: float | None = None  # the ambient the soak relaxed to

    @property
    def untrusted(self) -> bool:
        """A stored state existed but contradicted the measurement or could not be checked."""
        return self.kind in (StartKind.REINIT, StartKind.UNCHECKED)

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
        return ", ".join(parts) + f" ({self.reason})"


def plan_start(
    cooldown: CoolDown,
    decoded: Decoded | None,
    now_wall_ns: int,
    temp_coolant_K: float | None,
    temp_ambient_K: float | None,
    params: StartParams | None = None,
) -> StartPlan:
    """Choose the initial state. Inputs that are missing (None, or not finite) are not used:
    without a coolant measurement a stored state is taken unchecked (and untrusted), without
    an ambient the one stored with the state, or the coolant temperature, stands in."""
    p = params or StartParams()
    coolant = _finite(temp_coolant_K)
    ambient = _finite(temp_ambient_K)
    stored = decoded.stored if decoded is not None and decoded.status.usable else None
    if stored is None:
        why = decoded.status.value if decoded is not None else "no state file configured"
        return _fresh(cooldown, StartKind.COLD, why, coolant, ambient, p)

    elapsed_s = max(stored.age_s(now_wall_ns), 0.0)  # within the future tolerance: now
    soak_ambient = _soak_ambient(stored, ambient)
    predicted = cooldown.propagate(stored.state, elapsed_s, soak_ambient)
    predicted_out = float(predicted.temps_K[ENGINE_OUTLET])

    def restored(kind: StartKind, reason: str, uncertainty_K: float) -> StartPlan:
        return StartPlan(
            kind, predicted, reason, uncertainty_K, elapsed_s, predicted_out, coolant, soak_ambient
        )

    if coolant is None:
        # No evidence either way: the stored state is the best guess, but it is not checked.
        return restored(
            StartKind.UNCHECKED, "no coolant measurement to check it against", p.plausible_band_K
        )
    gap = coolant - predicted_out
    if abs(gap) <= p.plausible_band_K:
        return restored(
            StartKind.WARM,
            f"prediction within {abs(gap):.1f} K of the measurement",
            p.sensor_tolerance_K,
        )
    cause = "warmer" if gap > 0 else "colder"
    hint = " (block heater?)" if gap > 0 else " (longer soak than the clock says?)"
    fresh = _fresh(
        cooldown,
        StartKind.REINIT,
        f"measured coolant {abs(gap):.1f} K {cause} than the cool-down allows{hint}",
        coolant,
        ambient if ambient is not None else soak_ambient,
        p,
        extra_uncertainty_K=abs(gap),
    )
    return StartPlan(
        fresh.kind, fresh.state, fresh.reason, fresh.uncertainty_K, elapsed_s, predicted_out,
        coolant, fresh.temp_ambient_K,
    )  # fmt: skip


def _fresh(
    cooldown: CoolDown,
    kind: StartKind,
    reason: str,
    coolant: float | None,
    ambient: float | None,
    p: StartParams,
    extra_uncertainty_K: float = 0.0,
) -> StartPlan:
    if coolant is None and ambient is None:
        # Nothing measured at all: a soaked engine at a mild ambient; the outputs stay
        # "initialising" until the inputs arrive and the shadow has converged.
        temp = 293.15
        state = State.uniform(temp)
        return StartPlan(kind, state, reason + "; nothing measured", 50.0)
    coolant_K = coolant if coolant is not None else ambient
    ambient_K = ambient if ambient is not None else coolant_K
    assert coolant_K is not None and ambient_K is not None
    state = cooldown.soak_profile(coolant_K, ambient_K)
    uncertainty = max(abs(coolant_K - ambient_K), extra_uncertainty_K) + p.sensor_tolerance_K
    if coolant is None:
        uncertainty = max(uncertainty, 50.0)  # the engine may be anywhere between cold and hot
    return StartPlan(
        kind, state, reason, uncertainty, measured_coolant_K=coolant, temp_ambient_K=ambient_K
    )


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


class Convergence:
    """Whether the model has forgotten its uncertain initial state (see the module doc).

    Call `step` after each model step with the state before and after it, the inputs and dt.
    `done` latches: once converged, the start is over and nothing more is computed.
    """

    def __init__(self, model: Model, plan: StartPlan, params: StartParams | None = None) -> None:
        p = params or StartParams()
        self._model = model
        self._tol = p.converged_K
        error = np.full(len(plan.state.temps_K) + 1, plan.uncertainty_K)
        error[-1] = 0.0  # the constant row of the augmented state
        if plan.measured_coolant_K is not None:
            error[ENGINE_OUTLET] = p.sensor_tolerance_K
        self._error = error
        # Without a coolant measurement nothing of the error is seen.
        self._seen = ENGINE_OUTLET if plan.measured_coolant_K is not None else None
        self.spread_K = self._spread(error)
        self.done = self.spread_K <= self._tol

    def _spread(self, error: FloatArray) -> float:
        seen = error[self._seen] if self._seen is not None else 0.0
        unseen = float(np.max(np.abs(error[list(PUBLISHED_NODES)] - seen)))
        return unseen if math.isfinite(unseen) else math.inf

    def step(self, before: State, after: State, inputs: Inputs, dt_s: float) -> bool:
        """Carry the error over the step `before` -> `after`; True once converged."""
        if self.done:
            return True
        shadow = State(before.x + self._error, before.pellet_K, before.opening, before.fan_on)
        shadow, _ = self._model.step(shadow, inputs, dt_s)
        self._error = shadow.x - after.x
        self.spread_K = self._spread(self._error)
        if self.spread_K <= self._tol:
            self.done = True
        return self.done
