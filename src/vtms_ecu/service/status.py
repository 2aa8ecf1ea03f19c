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
from vtms_ecu.supervision.sigma import NOT_AVAILABLE, OutputSigmas
from vtms_ecu.supervision.supervisor import Qualifiers, TickVerdict

__all__ = ["CoreSnapshot", "CoreStatus", "StartHook"]


class StartHook(Protocol):
    """See :meth:`~vtms_ecu.service.core.ServiceCore.set_start_hook`."""

    def initial_state(self, verdict: TickVerdict, t_ns: int) -> State | None: ...

    def after_step(self, before: State, after: State, inputs: Inputs, dt_s: float) -> None: ...

    def adjust(self, verdict: TickVerdict) -> TickVerdict: ...


@dataclass(frozen=True)
class CoreSnapshot:
    """What must survive a restart: the model state and the vehicle it belongs to.

    ``model_state`` is None while the model has not started. ``supervision`` is reserved for
    supervision state that must survive (None in this version).
    """

    t_ns: int
    vehicle_id: str
    vehicle_digest: str
    model_state: State | None
    supervision: Mapping[str, object] | None = None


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
