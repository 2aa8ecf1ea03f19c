"""An open-loop reference of the engine-out coolant: the energy balance without the sensor.

The observer corrects the state from the coolant sensor, and its heat bias can absorb up to
half of the wall heat, so a sensor that drifts slowly drags the corrected model with it. The
reference runs the same network on the same inputs without any correction: what the fuel
burnt, the radiator and the ambient allow, nothing else. Its error grows with time (model
error is not corrected), so it is re-seeded from the corrected state every ``horizon_s``,
two copies half a horizon apart: the older copy is always between ``horizon_s / 2`` and
``horizon_s`` old, so a drift that builds up a given offset within half a horizon is seen by
a copy seeded before it started. Each copy keeps the observer's heat bias of its seed time
(what the sensor had taught about the wall heat while it was trusted: a cabin heater, a fouled
radiator), applied the way the observer applies it. The caller stops re-seeding while the
sensor is suspect.
Pure: time comes in as ``t_ns``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.network import Inputs, Model, State
from vtms_ecu.model.params import ENGINE_OUTLET, N_NODES

__all__ = ["OpenLoopReference"]

_NS = 1_000_000_000


@dataclass
class _Copy:
    state: State
    seeded_ns: int
    heat_bias: float = 0.0


@dataclass
class OpenLoopReference:
    """Two open-loop copies of the model, re-seeded alternately every half ``horizon_s``."""

    model: Model
    horizon_s: float = 600.0
    _copies: list[_Copy] = field(init=False, default_factory=list)
    _next_seed_ns: int | None = field(init=False, default=None)
    _split_per_C: FloatArray = field(init=False)

    def __post_init__(self) -> None:
        split = np.zeros(N_NODES)
        for node, share in self.model.params.heat_input.split:
            split[node] += share
        capacity = np.asarray(self.model.params.capacity_J_per_K, dtype=np.float64)
        self._split_per_C = split / capacity  # K per J of wall heat into each node

    def seed(self, state: State, t_ns: int, heat_bias: float = 0.0) -> None:
        """Start both copies from ``state`` (a start or a re-initialisation the physics agreed
        with): nothing older is known."""
        self._copies = [_Copy(state, t_ns, heat_bias), _Copy(state, t_ns, heat_bias)]
        self._next_seed_ns = t_ns + round(self.horizon_s / 2 * _NS)

    def clear(self) -> None:
        self._copies = []
        self._next_seed_ns = None

    def step(self, inputs: Inputs, dt_s: float) -> None:
        """Advance both copies open loop over ``dt_s``."""
        for c in self._copies:
            new, info = self.model.step(c.state, inputs, dt_s)
            if c.heat_bias != 0.0:
                x = new.x.copy()
                x[:N_NODES] += c.heat_bias * (dt_s * info.wall_heat_W) * self._split_per_C
                new = new._replace(x=x)
            c.state = new

    def reseed_due(self, t_ns: int, state: State, heat_bias: float = 0.0) -> None:
        """Replace the older copy with ``state`` when half a horizon has passed."""
        if self._next_seed_ns is None or t_ns < self._next_seed_ns or not self._copies:
            return
        oldest = min(range(len(self._copies)), key=lambda i: self._copies[i].seeded_ns)
        self._copies[oldest] = _Copy(state, t_ns, heat_bias)
        self._next_seed_ns = t_ns + round(self.horizon_s / 2 * _NS)

    def engine_out_K(self) -> float | None:
        """The oldest copy's engine-out coolant [K] (None: not seeded)."""
        if not self._copies:
            return None
        oldest = min(self._copies, key=lambda c: c.seeded_ns)
        return float(oldest.state.temps_K[ENGINE_OUTLET])

    def state(self) -> State | None:
        """The oldest copy's state (None: not seeded)."""
        if not self._copies:
            return None
        return min(self._copies, key=lambda c: c.seeded_ns).state

    def age_s(self, t_ns: int) -> float:
        """How long ago the oldest copy was seeded [s] (0: not seeded)."""
        if not self._copies:
            return 0.0
        return (t_ns - min(c.seeded_ns for c in self._copies)) / _NS
