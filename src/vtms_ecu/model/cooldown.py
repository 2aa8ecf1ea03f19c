"""Cool-down after key-off: the exact solution of the network with no flow and no heat input.

With the engine off and both pumps standing, the network of `Model.step` is linear with
constant coefficients. In the excess over the ambient temperature, u = T - T_ambient,

    C du/dt = -L u

where L (conduction, the convection floors at zero flow, the ambient losses; see
`Model.zero_flow_conductance_W_per_K`) is symmetric. So is S = C^-1/2 L C^-1/2 = Q diag(lambda) Q^T,
and

    u(t) = C^-1/2 Q exp(-lambda t) Q^T C^1/2 u(0)

holds exactly for any t, from a second to a month: one eigendecomposition per vehicle, then a
handful of exponentials per propagation; no time loop and no scipy.

The thermostat pellet is a first-order lag (time constant tau) on the engine-outlet node. With
T_out(t) - T_ambient = sum_k a_k exp(-lambda_k t) the lag has the closed form

    p(t) - T_ambient = (p(0) - T_ambient) exp(-t/tau)
                       + sum_k a_k (exp(-lambda_k t) - exp(-t/tau)) / (1 - lambda_k tau)

The thermostat opening and the thermostatic fan switch follow the model's own hysteresis rules
along the trajectory, evaluated on a time grid (dense over the first hours, geometric beyond):
they depend on the extremes the pellet and the outlet pass through, not only on the end point.

Glossary
    elapsed_s            wall-clock time the engine was off
    temp_ambient_K       the ambient temperature the network relaxes to (held constant)
    time_constants_s     1 / lambda_k, slowest first
"""

from __future__ import annotations

import math

import numpy as np

from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.network import Model, State
from vtms_ecu.model.params import ENGINE_OUTLET, N_NODES, interp1

# Hysteresis grid: uniform over the first DENSE_SPAN_S (the heat soak after key-off and the
# pellet's lag play out within minutes), geometric beyond. The grid only decides where the
# opening and the fan switch are re-evaluated; the temperatures at the end are exact.
DENSE_SPAN_S = 7200.0
DENSE_POINTS = 241
GEOMETRIC_POINTS = 64
# 1 - lambda * tau closer to zero than this uses the limit t/tau exp(-t/tau) of the lag term.
_RESONANCE = 1e-9


class CoolDown:
    """The zero-flow network of one vehicle, decomposed once; `propagate` is pure."""

    def __init__(self, model: Model) -> None:
        self.model = model
        p = model.params
        cap = np.array(p.capacity_J_per_K, dtype=np.float64)
        lap = model.zero_flow_conductance_W_per_K()
        inv_sqrt_c = 1.0 / np.sqrt(cap)
        sym = inv_sqrt_c[:, None] * lap * inv_sqrt_c[None, :]
        lam, q = np.linalg.eigh(0.5 * (sym + sym.T))
        # L is positive semi-definite; round-off can leave the smallest eigenvalue at -1e-18.
        self._lam: FloatArray = np.maximum(lam, 0.0)
        self._to_modes: FloatArray = q.T * np.sqrt(cap)[None, :]  # modes from u: Q^T C^1/2
        self._from_modes: FloatArray = inv_sqrt_c[:, None] * q  # u from modes: C^-1/2 Q
        self._tau_s = p.thermostat.time_constant_s
        slow = self._from_modes[:, int(np.argmin(self._lam))]
        out = slow[ENGINE_OUTLET]
        if abs(out) > 1e-12 * float(np.abs(slow).max()):
            shape = slow / out
        else:  # the outlet takes no part in the slowest mode: no shape to learn from it
            shape = np.ones(N_NODES)
        self._soak_shape: FloatArray = np.clip(shape, 0.0, 1.0)

    @property
    def time_constants_s(self) -> tuple[float, ...]:
        """Time constants of the cool-down modes, slowest first (inf for a mode with no loss)."""
        with np.errstate(divide="ignore"):
            taus = 1.0 / np.sort(self._lam)
        return tuple(float(t) for t in taus)

    @property
    def soak_shape(self) -> FloatArray:
        """Excess over ambient per node relative to the engine outlet in the slowest mode,
        clipped to [0, 1] (see `soak_profile`)."""
        shape: FloatArray = self._soak_shape.copy()
        return shape

    def temps_at(self, state: State, times_s: FloatArray, temp_ambient_K: float) -> FloatArray:
        """Node temperatures at each of `times_s` after key-off, shape (len(times_s), nodes)."""
        t = np.asarray(times_s, dtype=np.float64)
        modes = self._to_modes @ (state.temps_K - temp_ambient_K)
        decay = np.exp(-np.outer(t, self._lam))
        temps: FloatArray = temp_ambient_K + (decay * modes[None, :]) @ self._from_modes.T
        return temps

    def propagate(self, state: State, elapsed_s: float, temp_ambient_K: float) -> State:
        """The state after `elapsed_s` with the engine off, relaxing toward `temp_ambient_K`."""
        if not (math.isfinite(elapsed_s) and elapsed_s >= 0.0):
            raise ValueError(f"elapsed_s must be a finite number >= 0, got {elapsed_s!r}")
        if not math.isfinite(temp_ambient_K):
            raise ValueError(f"temp_ambient_K must be finite, got {temp_ambient_K!r}")
        if elapsed_s == 0.0:
            return state
        grid = _grid(elapsed_s)
        modes = self._to_modes @ (state.temps_K - temp_ambient_K)
        decay = np.exp(-np.outer(grid, self._lam))  # (points, modes)
        outlet_amp = self._from_modes[ENGINE_OUTLET] * modes  # a_k
        outlet = temp_ambient_K + decay @ outlet_amp
        pellet = temp_ambient_K + self._pellet_excess(
            grid, decay, outlet_amp, state.pellet_K - temp_ambient_K
        )
        temps = temp_ambient_K + self._from_modes @ (decay[-1] * modes)
        opening, fan_on = self._hysteresis(
            outlet.tolist(), pellet.tolist(), state.opening, state.fan_on
        )
        return State.from_temps(temps, float(pellet[-1]), opening, fan_on)

    def soak_profile(self, temp_coolant_K: float, temp_ambient_K: float) -> State:
        """A plausible state from one coolant and one ambient measurement, no history.

        The shape a natural soak leaves behind is the slowest cool-down mode. Nodes that
        mode puts further from ambient than the engine outlet (the metal, the oil and the
        jacket coolant, which the pump mixes with the sensor's coolant within seconds of a
        start) are capped at the measured value: the measurement is the only evidence of
        them. Nodes that cool faster (radiator, heater) keep their share of the excess. Every
        node lies between the ambient and the measured coolant temperature.
        """
        excess = temp_coolant_K - temp_ambient_K
        temps = temp_ambient_K + excess * self._soak_shape
        temps[ENGINE_OUTLET] = temp_coolant_K
        th = self.model.params.thermostat
        opening = interp1(temp_coolant_K, th.heating_temps_K, th.heating_opening)
        fan_on = temp_coolant_K >= self.model.params.fan.switch_on_K
        return State.from_temps(temps, temp_coolant_K, opening, fan_on)

    def _pellet_excess(
        self, t: FloatArray, decay: FloatArray, outlet_amp: FloatArray, pellet0: float
    ) -> FloatArray:
        tau = self._tau_s
        lag = np.exp(-t / tau)
        denom = 1.0 - self._lam * tau
        resonant = np.abs(denom) < _RESONANCE
        safe = np.where(resonant, 1.0, denom)
        terms = (decay - lag[:, None]) / safe[None, :]
        if resonant.any():
            terms[:, resonant] = (t / tau * lag)[:, None]
        out: FloatArray = pellet0 * lag + terms @ outlet_amp
        return out

    def _hysteresis(
        self, outlet_K: list[float], pellet_K: list[float], opening: float, fan_on: bool
    ) -> tuple[float, bool]:
        """The thermostat and fan-switch rules of `Model.step`, applied along the samples."""
        p = self.model.params
        th, fan = p.thermostat, p.fan
        for t_out, pellet in zip(outlet_K[:-1], pellet_K[1:], strict=True):
            fan_on = t_out >= fan.switch_on_K or (fan_on and t_out > fan.switch_off_K)
            lower = interp1(pellet, th.heating_temps_K, th.heating_opening)
            upper = interp1(pellet, th.cooling_temps_K, th.cooling_opening)
            opening = min(max(opening, lower), upper)
        return opening, fan_on


def _grid(elapsed_s: float) -> FloatArray:
    dense = np.linspace(0.0, min(elapsed_s, DENSE_SPAN_S), DENSE_POINTS)
    if elapsed_s <= DENSE_SPAN_S:
        return dense
    tail = np.geomspace(DENSE_SPAN_S, elapsed_s, GEOMETRIC_POINTS)
    return np.concatenate((dense, tail[1:]))
