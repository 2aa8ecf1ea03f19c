"""Persistence wired into the service core: the start plan, periodic saves, the clean stop.

    persist = CorePersistence(core, path, save_period_s=10.0)   # wall clock: time.time_ns
    persist.load()                       # before the loop: reads (or sets aside) the file
    ... per tick: frames = core.tick(t_ns); persist.after_tick(t_ns)
    persist.close()                      # clean stop: the final state, written and synced

The core calls back (:meth:`ServiceCore.set_start_hook`): when the supervision ends INIT (a
plausible coolant value, or the file alone when the sensor stays out), `initial_state` makes
the start decision (`vtms_ecu.persistence.warmstart`) with the measured coolant, ambient and
operating point; a late coolant value re-checks an unchecked start (`recheck`). An untrusted
start (re-initialised, unchecked, or a file set aside) is reported to the supervision
(`RestoredStateUntrusted`, DEGRADED) until every output has converged. The published mode and
qualifiers are the supervision's, never changed here. The wall clock is only used for the age
of the file; ticks run on the loop's monotonic time.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from vtms_ecu.model.network import Model, State
from vtms_ecu.persistence.runtime import DEFAULT_SAVE_PERIOD_S, StatePersistence
from vtms_ecu.persistence.store import LoadOutcome, check_state_path
from vtms_ecu.persistence.warmstart import StartParams, StartPlan
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.service.status import measured_ambient, running_inputs
from vtms_ecu.supervision.supervisor import TickVerdict

if TYPE_CHECKING:
    from vtms_ecu.config import ServiceConfig
    from vtms_ecu.service.daemon import Daemon

__all__ = ["CorePersistence", "attach"]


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
        self.untrusted = False  # RestoredStateUntrusted reported and not yet cleared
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
            t_ns,
            self.wall_ns(),
            state,
            self._ambient_K,
            dict(snap.supervision or {}),
            snap.heat_bias,
        )

    def close(self) -> None:
        """Clean stop: write the final state (when the model ran) and wait for the disk."""
        state = self.core.model_state
        if state is None or self._ambient_K is None:
            self.store.close()
            return
        snap = self.core.snapshot()
        self.store.close(
            self.wall_ns(), state, self._ambient_K, dict(snap.supervision or {}), snap.heat_bias
        )

    # -- the core's hook -------------------------------------------------------------------

    @property
    def has_stored_state(self) -> bool:
        return self.store.has_stored_state

    def initial_state(self, verdict: TickVerdict, t_ns: int) -> StartPlan:
        plan = self.store.plan(
            self.wall_ns(),
            verdict.measurement_K,  # the plausible coolant sensor value, if any
            measured_ambient(verdict),
            running_inputs(verdict),
        )
        self._set_plan(plan, t_ns)
        return plan

    def recheck(self, state: State, verdict: TickVerdict, t_ns: int) -> StartPlan:
        assert self.plan is not None and verdict.measurement_K is not None
        plan = self.store.recheck(
            self.plan,
            state,
            verdict.measurement_K,
            measured_ambient(verdict),
            running_inputs(verdict),
        )
        self._set_plan(plan, t_ns)
        return plan

    def _set_plan(self, plan: StartPlan, t_ns: int) -> None:
        self.plan = plan
        self.untrusted = plan.untrusted
        self.core.report_restored(not plan.untrusted, t_ns)

    def on_verdict(self, verdict: TickVerdict) -> None:
        # The ambient stored with the state: the last measured one; a substitute only while
        # none was ever measured (the cool-down after key-off relaxes toward it).
        measured = measured_ambient(verdict)
        if measured is not None:
            self._ambient_K = measured
        elif self._ambient_K is None:
            ambient = verdict.inputs.get("temp_ambient_K")
            if isinstance(ambient, float):
                self._ambient_K = ambient
        if self.untrusted and self.core.model_state is not None and self.core.converged.all:
            self.untrusted = False
            self.core.report_restored(True, verdict.t_ns)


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
