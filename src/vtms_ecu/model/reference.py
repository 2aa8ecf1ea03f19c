"""An open-loop reference of the engine-out coolant: the energy balance without the sensor.

The observer corrects the state from the coolant sensor, and its heat bias can absorb up to
half of the wall heat, so a sensor that drifts slowly drags the corrected model with it. The
reference runs the same network on the same inputs without any correction: what the fuel
burnt, the radiator and the ambient allow, nothing else. Its error grows with time (model
error is not corrected), so it is re-seeded from the corrected state every ``horizon_s``,
two copies half a horizon apart: the older copy is always between ``horizon_s / 2`` and
``horizon_s`` old, so a drift that builds up a given offset within half a horizon is seen by
a copy seeded before it started. The caller stops re-seeding while the sensor is suspect.
Pure: time comes in as ``t_ns``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from vtms_ecu.model.network import Inputs, Model, State
from vtms_ecu.model.params import ENGINE_OUTLET

__all__ = ["OpenLoopReference"]

_NS = 1_000_000_000


@dataclass
class _Copy:
    state: State
    seeded_ns: int


@dataclass
class OpenLoopReference:
    """Two open-loop copies of the model, re-seeded alternately every half ``horizon_s``."""

    model: Model
    horizon_s: float = 600.0
    _copies: list[_Copy] = field(init=False, default_factory=list)
    _next_seed_ns: int | None = field(init=False, default=None)

    def seed(self, state: State, t_ns: int) -> None:
        """Start both copies from ``state`` (a start or a re-initialisation the physics agreed
        with): nothing older is known."""
        self._copies = [_Copy(state, t_ns), _Copy(state, t_ns)]
        self._next_seed_ns = t_ns + round(self.horizon_s / 2 * _NS)

    def clear(self) -> None:
        self._copies = []
        self._next_seed_ns = None

    def step(self, inputs: Inputs, dt_s: float) -> None:
        """Advance both copies open loop over ``dt_s``."""
        for c in self._copies:
            c.state, _ = self.model.step(c.state, inputs, dt_s)

    def reseed_due(self, t_ns: int, state: State) -> None:
        """Replace the older copy with ``state`` when half a horizon has passed."""
        if self._next_seed_ns is None or t_ns < self._next_seed_ns or not self._copies:
            return
        oldest = min(range(len(self._copies)), key=lambda i: self._copies[i].seeded_ns)
        self._copies[oldest] = _Copy(state, t_ns)
        self._next_seed_ns = t_ns + round(self.horizon_s / 2 * _NS)

    def engine_out_K(self) -> float | None:
        """The oldest copy's engine-out coolant [K] (None: not seeded)."""
        if not self._copies:
            return None
        oldest = min(self._copies, key=lambda c: c.seeded_ns)
        return float(oldest.state.temps_K[ENGINE_OUTLET])

    def age_s(self, t_ns: int) -> float:
        """How long ago the oldest copy was seeded [s] (0: not seeded)."""
        if not self._copies:
            return 0.0
        return (t_ns - min(c.seeded_ns for c in self._copies)) / _NS
