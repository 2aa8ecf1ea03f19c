"""What the supervision answers: per-frame and per-tick verdicts, qualifiers, the mode filter."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

from vtms_ecu.canio.faults import FaultFlag, Qualifier, ServiceMode
from vtms_ecu.supervision.inputs import SiValue

__all__ = ["QUALIFIER_OF_MODE", "FrameVerdict", "ModeFilter", "Qualifiers", "TickVerdict"]

_SEVERITY = {ServiceMode.NORMAL: 0, ServiceMode.DEGRADED: 1, ServiceMode.FALLBACK: 2}
QUALIFIER_OF_MODE = {
    ServiceMode.INIT: Qualifier.NOT_AVAILABLE,
    ServiceMode.NORMAL: Qualifier.VALID,
    ServiceMode.DEGRADED: Qualifier.DEGRADED,
    ServiceMode.FALLBACK: Qualifier.SUBSTITUTE,
}


@dataclass(frozen=True, slots=True)
class Qualifiers:
    """Qualifier of each published virtual temperature."""

    stagnant_coolant: Qualifier
    valve_bridge: Qualifier
    coolant_engine_out_model: Qualifier
    oil: Qualifier

    @classmethod
    def all(cls, q: Qualifier) -> Qualifiers:
        return cls(q, q, q, q)


@dataclass(frozen=True, slots=True)
class FrameVerdict:
    """What the supervision made of one frame: used at all, and which signals it refused."""

    message: str
    accepted: bool
    rejected_signals: tuple[str, ...] = ()


@dataclass(frozen=True, slots=True)
class TickVerdict:
    """The state of the inputs at one tick and what the model should run on.

    ``inputs`` holds the model's boundary signals by SI name (the fields of
    ``vtms_ecu.model.network.Inputs``), substitutes included. ``initial_temp_K`` is the
    temperature a cold start would give every node: the measured coolant, else the ambient.
    ``start_model`` is True at the tick where INIT ends. ``measurement_K`` is the plausible
    coolant sensor value the observer may correct with (None: run open loop).
    ``reinit_K`` (from :meth:`Supervisor.on_model`) asks to re-initialise the model state from
    that coolant temperature: every node at it if ``reinit_from_scratch`` (the state was
    invalid), else the state shifted onto it (divergence). ``valve_bridge_margin_K`` is added
    to the published valve bridge (non-zero in FALLBACK: it errs hot). ``arbitration`` says
    what the model-sensor arbitration decided at this tick ("" nothing new), for the log;
    ``reinit_to_reference`` asks to put the state back on the open-loop reference (a sensor
    that dragged the corrected model before it was found out).
    """

    t_ns: int
    mode: ServiceMode
    faults: FaultFlag
    qualifiers: Qualifiers
    inputs: Mapping[str, SiValue]
    substituted: tuple[str, ...]
    initial_temp_K: float
    start_model: bool = False
    timed_out: tuple[str, ...] = ()
    measurement_K: float | None = None
    reinit_K: float | None = None
    reinit_from_scratch: bool = False
    valve_bridge_margin_K: float = 0.0
    reason: str = ""
    arbitration: str = ""
    reinit_to_reference: bool = False


@dataclass
class ModeFilter:
    """The worst target of the last ``recovery_ns``; DEGRADED at least after a FALLBACK."""

    recovery_ns: int
    fallback_recovery_ns: int
    _last_ns: dict[ServiceMode, int] = field(default_factory=dict)

    def update(self, target: ServiceMode, t_ns: int) -> ServiceMode:
        self._last_ns[target] = t_ns
        mode = target
        for candidate, last in self._last_ns.items():
            if _SEVERITY[candidate] > _SEVERITY[mode] and t_ns - last < self.recovery_ns:
                mode = candidate
        fallback = self._last_ns.get(ServiceMode.FALLBACK)
        if (
            mode is ServiceMode.NORMAL
            and fallback is not None
            and t_ns - fallback < self.fallback_recovery_ns
        ):
            mode = ServiceMode.DEGRADED
        return mode
