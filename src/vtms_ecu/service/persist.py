"""Persistence wired into the service core: warm start at INIT's end, periodic saves, stop.

    persist = CorePersistence(core, path, save_period_s=10.0)   # wall clock: time.time_ns
    persist.load()                       # before the loop: reads (or sets aside) the file
    ... per tick: frames = core.tick(t_ns); persist.after_tick(t_ns)
    persist.close()                      # clean stop: the final state, written and synced

The core calls back (:meth:`ServiceCore.set_start_hook`): when the supervision ends INIT (every
input seen once), `initial_state` makes the start decision with the first measured coolant and
ambient temperatures (`vtms_ecu.persistence.warmstart`); every model step goes to the start
gate's convergence; `adjust` holds the published mode, qualifiers and faults back until the
start is complete (cold: ServiceMode INIT, qualifier 3; re-initialised or unchecked:
RestoredStateUntrusted, at least DEGRADED and qualifier 1). The wall clock is only used for
the age of the file; ticks run on the loop's monotonic time.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from vtms_ecu.canio.faults import ServiceMode
from vtms_ecu.model.network import Inputs, Model, State
from vtms_ecu.persistence.runtime import DEFAULT_SAVE_PERIOD_S, StartGate, StatePersistence
from vtms_ecu.persistence.store import LoadOutcome, check_state_path
from vtms_ecu.persistence.warmstart import StartParams, StartPlan
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.supervision.supervisor import Qualifiers, TickVerdict

if TYPE_CHECKING:
    from vtms_ecu.config import ServiceConfig
    from vtms_ecu.service.daemon import Daemon

__all__ = ["CorePersistence", "attach"]

_SEVERITY = {
    ServiceMode.INIT: 3,
    ServiceMode.FALLBACK: 2,
    ServiceMode.DEGRADED: 1,
    ServiceMode.NORMAL: 0,
}


class CorePersistence:
    """The state file of one `ServiceCore` (see the module doc)."""

    def __init__(
        self,
        core: ServiceCore,
        path: Path,
        *,
        save_period_s: float = DEFAULT_SAVE_PERIOD_S,
        wall_ns: Callable[[], int] = time.time_ns,
        params: StartParams | None = None,
        background: bool = True,
    ) -> None:
        self.core = core
        self.wall_ns = wall_ns
        self.store = StatePersistence(
            Path(path),
            Model(core.vehicle.thermal),
            vehicle_id=core.vehicle.id,
            vehicle_digest=core.vehicle.digest,
            save_period_s=save_period_s,
            params=params,
            background=background,
        )
        self.plan: StartPlan | None = None
        self.gate: StartGate | None = None
        self._ambient_K: float | None = None
        core.set_start_hook(self)

    # -- the loop's calls ------------------------------------------------------------------

    def load(self) -> LoadOutcome:
        return self.store.load(self.wall_ns())

    def after_tick(self, t_ns: int) -> bool:
        """Save when a period has passed (the write happens in the background)."""
        state = self.core.model_state
        if state is None or self._ambient_K is None:
            return False
        snap = self.core.snapshot()
        return self.store.tick(
            t_ns, self.wall_ns(), state, self._ambient_K, dict(snap.supervision or {})
        )

    def close(self) -> None:
        """Clean stop: write the final state (when the model ran) and wait for the disk."""
        state = self.core.model_state
        if state is None or self._ambient_K is None:
            self.store.close()
            return
        snap = self.core.snapshot()
        self.store.close(self.wall_ns(), state, self._ambient_K, dict(snap.supervision or {}))

    # -- the core's hook -------------------------------------------------------------------

    def initial_state(self, verdict: TickVerdict, t_ns: int) -> State | None:
        coolant = _number(verdict.measurement_K)  # the plausible coolant sensor value, if any
        self.plan = self.store.plan(self.wall_ns(), coolant, _measured_ambient(verdict))
        self.gate = StartGate(self.store.model, self.plan, self.store.params)
        # The supervision holds its own mode for an untrusted state; the gate's hold-back in
        # `adjust` applies in any case.
        self.core.report_restored(not self.plan.untrusted or self.gate.complete, t_ns)
        return self.plan.state

    def after_step(self, before: State, after: State, inputs: Inputs, dt_s: float) -> None:
        gate = self.gate
        if gate is not None and not gate.complete:
            gate.step(before, after, inputs, dt_s)
            if gate.complete and self.plan is not None and self.plan.untrusted:
                self.core.report_restored(True, None)

    def adjust(self, verdict: TickVerdict) -> TickVerdict:
        # The ambient stored with the state: the last measured one; a substitute only while
        # none was ever measured (the cool-down after key-off relaxes toward it).
        measured = _measured_ambient(verdict)
        if measured is not None:
            self._ambient_K = measured
        elif self._ambient_K is None:
            self._ambient_K = _number(verdict.inputs.get("temp_ambient_K"))
        gate = self.gate
        if gate is None or gate.complete:
            return verdict
        forced = gate.mode
        mode = verdict.mode
        if forced is not None and _SEVERITY[forced] > _SEVERITY[mode]:
            mode = forced
        floor = gate.min_qualifier
        q = verdict.qualifiers
        qualifiers = Qualifiers(
            max(q.stagnant_coolant, floor),
            max(q.valve_bridge, floor),
            max(q.coolant_engine_out_model, floor),
            max(q.oil, floor),
        )
        return dataclasses.replace(
            verdict, mode=mode, qualifiers=qualifiers, faults=verdict.faults | gate.fault
        )


def _measured_ambient(verdict: TickVerdict) -> float | None:
    """The ambient input unless it is a substitute (a held or conservative value)."""
    if "temp_ambient_K" in verdict.substituted:
        return None
    return _number(verdict.inputs.get("temp_ambient_K"))


def _number(x: object) -> float | None:
    if isinstance(x, int | float) and not isinstance(x, bool):
        return float(x)
    return None


def attach(daemon: Daemon, config: ServiceConfig) -> CorePersistence | None:
    """Persistence for `vtms-ecu run` when `state_file` is configured (None otherwise).

    Checks before the loop that the state file's directory is writable (StateFileError),
    reads the file, and hooks the saves into the daemon's ticks and stop.
    """
    if config.state_file is None:
        return None
    check_state_path(config.state_file)
    persist = CorePersistence(daemon.core, config.state_file, save_period_s=config.save_period_s)
    persist.load()
    daemon.add_tick_hook(lambda _core, t_ns: persist.after_tick(t_ns))
    daemon.add_stop_hook(lambda _core, _t_ns: persist.close())
    return persist
