"""Persistence as the service uses it: load at start, save periodically and at a clean stop.

`StatePersistence` owns the state file of one service run. The real-time loop only encodes a
snapshot (tens of microseconds) and hands the bytes to a writer thread, which does the slow,
durable part (write, fsync, rename, fsync of the directory); the loop never waits for the disk.
A newer snapshot replaces one the writer has not started yet. Each snapshot is taken early
enough (one loop tick plus the recent write time before the period ends) that its write is
complete before the file on disk is one save period old: the file is never older than the
save period while the loop keeps its deadlines. `close()` (the clean stop) writes the last
snapshot itself and waits for it.

`StartGate` turns a `StartPlan` and its `Convergence` into what the service publishes while
the start is not complete: ServiceMode INIT and qualifier 3 after a cold start, the
`RestoredStateUntrusted` fault and at least qualifier 1 after a re-initialisation.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vtms_ecu.canio.faults import FaultFlag, Qualifier, ServiceMode
from vtms_ecu.model.cooldown import CoolDown
from vtms_ecu.model.network import Inputs, Model, State
from vtms_ecu.persistence.fileformat import StoredState, encode, next_sequence
from vtms_ecu.persistence.store import LoadOutcome, load_for_start, write_atomic
from vtms_ecu.persistence.warmstart import (
    Convergence,
    StartKind,
    StartParams,
    StartPlan,
    plan_start,
)

__all__ = ["DEFAULT_SAVE_PERIOD_S", "StartGate", "StatePersistence"]

DEFAULT_SAVE_PERIOD_S = 10.0
_log = logging.getLogger(__name__)
_NS = 1_000_000_000
# The least time a durable write is assumed to take (measured here: 7-25 ms).
WRITE_BUDGET_FLOOR_NS = 50_000_000


@dataclass
class SaveCounters:
    saves: int = 0  # files written
    replaced: int = 0  # snapshots superseded before the writer took them
    failures: int = 0
    last_write_s: float = 0.0  # duration of the last write (fsyncs included)
    max_write_s: float = 0.0


class StatePersistence:
    """Load, plan the start and save for one vehicle at one path."""

    def __init__(
        self,
        path: Path,
        model: Model,
        *,
        vehicle_id: str,
        vehicle_digest: str,
        save_period_s: float = DEFAULT_SAVE_PERIOD_S,
        params: StartParams | None = None,
        background: bool = True,
    ) -> None:
        self.path = Path(path)
        self.model = model
        self.cooldown = CoolDown(model)
        self.vehicle_id = vehicle_id
        self.vehicle_digest = vehicle_digest
        self.period_ns = round(save_period_s * _NS)
        self.params = params or StartParams()
        self.counters = SaveCounters()
        self.outcome: LoadOutcome | None = None
        self._sequence = 0
        self._next_save_ns: int | None = None
        self._prev_tick_ns: int | None = None
        self._write_budget_ns = WRITE_BUDGET_FLOOR_NS
        self._pending: bytes | None = None
        self._cv = threading.Condition()
        self._closing = False
        self._last_error_log_ns = 0
        self._thread: threading.Thread | None = None
        if background:
            self._thread = threading.Thread(target=self._writer, name="state-writer", daemon=True)
            self._thread.start()

    # -- start -----------------------------------------------------------------------------

    def load(self, now_wall_ns: int) -> LoadOutcome:
        """Read the file (a bad one is set aside, one line logged). Never raises."""
        self.outcome = load_for_start(
            self.path,
            vehicle_id=self.vehicle_id,
            vehicle_digest=self.vehicle_digest,
            now_wall_ns=now_wall_ns,
        )
        stored = self.outcome.decoded.stored
        if stored is not None:
            self._sequence = stored.sequence
        return self.outcome

    def plan(
        self, now_wall_ns: int, temp_coolant_K: float | None, temp_ambient_K: float | None
    ) -> StartPlan:
        """The start decision with the first measurements (after `load`)."""
        decoded = self.outcome.decoded if self.outcome is not None else None
        plan = plan_start(
            self.cooldown, decoded, now_wall_ns, temp_coolant_K, temp_ambient_K, self.params
        )
        (_log.info if plan.kind is StartKind.WARM else _log.warning)(plan.log_line())
        return plan

    # -- saving ----------------------------------------------------------------------------

    def due(self, t_mono_ns: int) -> bool:
        """A save is due when waiting for the next tick would let its write end after the
        previous snapshot is one period old."""
        if self._next_save_ns is None:
            return True
        tick_ns = 0 if self._prev_tick_ns is None else max(0, t_mono_ns - self._prev_tick_ns)
        return t_mono_ns + tick_ns + self._write_budget_ns >= self._next_save_ns

    def snapshot(
        self,
        state: State,
        temp_ambient_K: float,
        now_wall_ns: int,
        supervision: Mapping[str, Any] | None = None,
    ) -> bytes:
        self._sequence = next_sequence(self._sequence)
        return encode(
            StoredState(
                state,
                self.vehicle_id,
                self.vehicle_digest,
                now_wall_ns,
                self._sequence,
                temp_ambient_K,
                dict(supervision or {}),
            )
        )

    def tick(
        self,
        t_mono_ns: int,
        now_wall_ns: int,
        state: State,
        temp_ambient_K: float,
        supervision: Mapping[str, Any] | None = None,
    ) -> bool:
        """Call every loop tick; saves when one is due (`due`). True if it queued a save."""
        due = self.due(t_mono_ns)
        self._prev_tick_ns = t_mono_ns
        if not due:
            return False
        # The period runs from this snapshot: the file must be replaced before it is that old.
        self._next_save_ns = t_mono_ns + self.period_ns
        try:
            data = self.snapshot(state, temp_ambient_K, now_wall_ns, supervision)
        except (ValueError, TypeError) as exc:  # a non-finite state is never stored
            self._failed(now_wall_ns, f"state not saved ({exc})")
            return False
        if self._thread is None:
            self._write(data)
        else:
            with self._cv:
                if self._pending is not None:
                    self.counters.replaced += 1
                self._pending = data
                self._cv.notify()
        return True

    def close(
        self,
        now_wall_ns: int | None = None,
        state: State | None = None,
        temp_ambient_K: float | None = None,
        supervision: Mapping[str, Any] | None = None,
    ) -> None:
        """Clean stop: stop the writer, then write the final snapshot (if given) and wait."""
        final = None
        if state is not None and temp_ambient_K is not None and now_wall_ns is not None:
            try:
                final = self.snapshot(state, temp_ambient_K, now_wall_ns, supervision)
            except (ValueError, TypeError) as exc:
                self._failed(now_wall_ns, f"final state not saved ({exc})")
        if self._thread is not None:
            with self._cv:
                self._closing = True
                if final is not None and self._pending is not None:
                    self._pending = None  # the final snapshot supersedes it
                    self.counters.replaced += 1
                self._cv.notify()
            self._thread.join()
            self._thread = None
        if final is not None:
            self._write(final)

    def _writer(self) -> None:
        while True:
            with self._cv:
                while self._pending is None and not self._closing:
                    self._cv.wait()
                data, self._pending = self._pending, None
                closing = self._closing
            if data is not None:
                self._write(data)
            if closing:
                return

    def _write(self, data: bytes) -> None:
        t0 = time.perf_counter()
        try:
            write_atomic(self.path, data)
        except OSError as exc:
            self._failed(time.time_ns(), f"cannot write ({exc.strerror or exc})")
            return
        took = time.perf_counter() - t0
        # The budget follows the slowest recent write and forgets a stall slowly.
        self._write_budget_ns = max(
            WRITE_BUDGET_FLOOR_NS, round(took * _NS), self._write_budget_ns * 9 // 10
        )
        self.counters.saves += 1
        self.counters.last_write_s = took
        self.counters.max_write_s = max(self.counters.max_write_s, took)

    def _failed(self, now_ns: int, message: str) -> None:
        self.counters.failures += 1
        if now_ns - self._last_error_log_ns >= _NS:  # at most one warning a second
            self._last_error_log_ns = now_ns
            _log.warning(
                "state file %s: %s (%d failures)", self.path, message, self.counters.failures
            )


class StartGate:
    """What the service publishes until the start is complete (see the module doc)."""

    def __init__(self, model: Model, plan: StartPlan, params: StartParams | None = None) -> None:
        self.plan = plan
        self.convergence = Convergence(model, plan, params)
        self._logged = self.convergence.done

    @property
    def complete(self) -> bool:
        return self.plan.kind is StartKind.WARM or self.convergence.done

    def step(self, before: State, after: State, inputs: Inputs, dt_s: float) -> None:
        if self.complete:
            return
        self.convergence.step(before, inputs, dt_s)
        if self.convergence.done and not self._logged:
            self._logged = True
            _log.info("start (%s) complete: the initial state is forgotten", self.plan.kind.value)

    @property
    def fault(self) -> FaultFlag:
        if not self.complete and self.plan.untrusted:
            return FaultFlag.RESTORED_STATE_UNTRUSTED
        return FaultFlag(0)

    @property
    def mode(self) -> ServiceMode | None:
        """The mode forced while incomplete (None: supervision decides)."""
        if self.complete:
            return None
        return ServiceMode.INIT if self.plan.kind is StartKind.COLD else ServiceMode.DEGRADED

    @property
    def min_qualifier(self) -> Qualifier:
        """No published temperature is better than this while the start is incomplete."""
        if self.complete:
            return Qualifier.VALID
        if self.plan.kind is StartKind.COLD:
            return Qualifier.NOT_AVAILABLE
        return Qualifier.DEGRADED
