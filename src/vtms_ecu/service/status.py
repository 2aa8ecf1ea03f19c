"""What :class:`~vtms_ecu.service.core.ServiceCore` hands out and takes in besides frames.

:class:`CoreStatus` is the core after its latest tick (terminal view, metrics, replay),
:class:`CoreSnapshot` what must survive a restart (persistence), :class:`StartHook` the
protocol by which persistence takes part in the model start. All are re-exported by
:mod:`vtms_ecu.service.core`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Protocol

from vtms_ecu.canio.faults import FaultFlag, ServiceMode
from vtms_ecu.model.network import Inputs, State
from vtms_ecu.persistence.warmstart import StartPlan
from vtms_ecu.supervision.sigma import NOT_AVAILABLE, OutputSigmas
from vtms_ecu.supervision.supervisor import Qualifiers, TickVerdict

__all__ = ["CoreSnapshot", "CoreStatus", "StartHook", "measured_ambient", "running_inputs"]


class StartHook(Protocol):
    """See :meth:`~vtms_ecu.service.core.ServiceCore.set_start_hook`.

    ``has_stored_state``: a usable stored state exists (the start need not wait for the
    coolant sensor). ``initial_state`` plans the start at the tick INIT ends; ``recheck``
    judges an unchecked start at the first plausible coolant value; ``on_verdict`` sees every
    published verdict (it cannot change it: what is published is what supervision says).
    """

    @property
    def has_stored_state(self) -> bool: ...

    def initial_state(self, verdict: TickVerdict, t_ns: int) -> StartPlan: ...

    def recheck(self, state: State, verdict: TickVerdict, t_ns: int) -> StartPlan: ...

    def on_verdict(self, verdict: TickVerdict) -> None: ...


def measured_ambient(verdict: TickVerdict) -> float | None:
    """The ambient input unless it is a substitute (a held or conservative value)."""
    if "temp_ambient_K" in verdict.substituted:
        return None
    return _number(verdict.inputs.get("temp_ambient_K"))


def running_inputs(verdict: TickVerdict) -> Inputs | None:
    """The model inputs of this tick when the engine runs (substitutes included), else None."""
    if not verdict.inputs.get("engine_running"):
        return None
    return Inputs(**verdict.inputs)  # type: ignore[arg-type]


def _number(x: object) -> float | None:
    if isinstance(x, int | float) and not isinstance(x, bool):
        return float(x)
    return None


@dataclass(frozen=True)
class CoreSnapshot:
    """What must survive a restart: the model state and the vehicle it belongs to.

    ``model_state`` is None while the model has not started. ``supervision`` is what the
    start decision needs besides the state: ``engine_running`` at the snapshot.
    """

    t_ns: int
    vehicle_id: str
    vehicle_digest: str
    model_state: State | None
    supervision: Mapping[str, object] | None = None
    heat_bias: float = 0.0  # the observer's learned relative wall-heat error


@dataclass(frozen=True)
class CoreStatus:
    """The core after its latest tick, for the terminal view, metrics and replay.

    ``temps_K`` are the published virtual temperatures by SI name
    (:data:`~vtms_ecu.service.outputs.OUTPUT_NODES`), as published (the cold-start estimate
    during INIT). ``sigmas_K`` is the published 1-sigma of each (fields named like
    ``qualifiers``'; NaN: not available, as ``VirtualTempSigma`` says). ``counters`` is a copy.
    """

    t_ns: int | None
    mode: ServiceMode
    faults: FaultFlag
    qualifiers: Qualifiers
    temps_K: Mapping[str, float]
    loop_lag_ns: int
    model_running: bool
    inputs: Mapping[str, float | bool | None]
    substituted: tuple[str, ...]
    counters: Mapping[str, int]
    #: Age of the last used frame of each input message at the latest tick [ns]; None: never.
    input_age_ns: Mapping[str, int | None] = field(default_factory=dict)
    sigmas_K: OutputSigmas = NOT_AVAILABLE
