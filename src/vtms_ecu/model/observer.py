"""State correction: a Kalman filter on the linearised network, fed by the coolant sensor.

The model predicts; while the physical engine-out coolant sensor is plausible, the filter
corrects every node from the one measured node, so that the unmeasured virtual temperatures
(the stagnant head-jacket coolant, the valve bridge) benefit from what the sensor sees. While
the sensor is not plausible (``measured_K=None``) the model runs open loop and the covariance
grows.

The filter state is the 12 node temperatures plus, optionally, one heat-input bias ``theta``
(the relative error of the wall heat from the maps, a random walk): a model whose combustion
heat is off by 20 % is then corrected for good, not only nudged back after each transient.
``theta`` acts on the wall-heat nodes as the extra heat ``theta * wall_heat_W`` split like the
wall heat.

Linearisation: the transition matrix ``F = d x1 / d x0`` comes from :meth:`Model.step` by
finite differences (12 extra steps), refreshed every ``relinearise_s`` or at once when the
operating regime changes (engine on/off, coolant flow starting or stopping). Between refreshes
each tick costs one covariance propagation and one scalar update (see ``vtms-ecu bench
observer`` for the cost). Pure numpy: no clock, no I/O.

Given the vehicle file's :class:`~vtms_ecu.model.uncertainty.Uncertainty`, the covariance also
carries what the sensor cannot correct: the sensitivity of the state to each adjustable
parameter (model/covariance.py), its Jacobian ``G = d x1 / d p`` by finite differences of
Model.step with the parameter perturbed through model/adjust.apply (one precompiled model per
parameter), refreshed with F; the wall-heat scale's column is the heat-bias column, every tick.
The gain, hence the estimate, does not depend on it; :meth:`Observer.variance` does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from vtms_ecu.model.adjust import BY_NAME, apply
from vtms_ecu.model.covariance import ErrorCovariance, prior_factor
from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.network import Inputs, Model, State, StepInfo
from vtms_ecu.model.params import (
    BLOCK_JACKET,
    ENGINE_OUTLET,
    N_NODES,
    NODE_INDEX,
    RADIATOR,
    SOLIDS,
)
from vtms_ecu.model.uncertainty import Uncertainty

__all__ = ["Observer", "ObserverParams", "ObserverStep", "hot_state", "reinitialise"]

SOLIDS_INDEX = tuple(NODE_INDEX[name] for name in SOLIDS)


@dataclass(frozen=True)
class ObserverParams:
    """Noise model and update rates of the filter (defaults tuned on the reference vehicle)."""

    measured_node: int = ENGINE_OUTLET
    # Model error growth per node [K per sqrt(s)]: the metal near the gas carries the heat-map
    # error, the coolant the flow and radiator errors.
    process_std_metal_K: float = 0.05
    process_std_coolant_K: float = 0.02
    measurement_std_K: float = 0.5  # sensor accuracy and 0.1 K bus resolution
    initial_std_K: float = 3.0  # a state started from the sensor: the metal may be that far off
    max_std_K: float = 40.0  # the covariance stops growing in long open-loop phases
    estimate_heat_bias: bool = True
    heat_bias_std_per_sqrt_s: float = 0.003  # the wall-heat error drifts slowly
    heat_bias_limit: float = 0.5  # |theta| <= 50 %
    innovation_gate_sigma: float = 5.0  # larger innovations are not used (supervision judges)
    relinearise_s: float = 5.0  # plus at once when the engine or the coolant flow starts/stops
    fd_delta_K: float = 0.05
    fd_delta_sigma: float = 0.25  # a parameter's finite-difference step, in its prior 1-sigma
    innovation_time_s: float = 30.0  # the mean square innovation's first-order lag


class ObserverStep(NamedTuple):
    """One observed step: the corrected state and what the filter did."""

    state: State
    info: StepInfo
    predicted_K: float  # the measured node as predicted by the model, before correction
    innovation_K: float  # measured - predicted; NaN when open loop
    corrected: bool
    correction_J: float  # heat the correction put into the network (state change times C)
    heat_bias: float  # the estimated relative wall-heat error


class Observer:
    """A Kalman filter around :meth:`Model.step`; call :meth:`step` once per tick.

    With ``uncertainty`` (the vehicle file's) the covariance carries the parameters' part too.
    """

    #: The parameter whose Jacobian column is the heat-bias column (refreshed every tick).
    HEAT_SCALE = "heat_input_scale"

    def __init__(
        self,
        model: Model,
        params: ObserverParams | None = None,
        uncertainty: Uncertainty | None = None,
    ) -> None:
        self.model = model
        self.params = p = params or ObserverParams()
        n = N_NODES + (1 if p.estimate_heat_bias else 0)
        self._n = n
        q = np.full(N_NODES, p.process_std_coolant_K**2)
        q[list(SOLIDS_INDEX)] = p.process_std_metal_K**2
        q_full = np.zeros(n)
        q_full[:N_NODES] = q
        if p.estimate_heat_bias:
            q_full[N_NODES] = p.heat_bias_std_per_sqrt_s**2
        self._capacity = np.array(model.params.capacity_J_per_K, dtype=np.float64)
        split = np.zeros(N_NODES)
        for node, share in model.params.heat_input.split:
            split[node] += share
        self._split_per_C = split / self._capacity  # K per J into each wall-heat node
        # The consider parameters: L (prior factor), one perturbed model per parameter.
        self._fd_models: tuple[tuple[int, Model, float], ...] = ()
        factor = np.zeros((0, 0))
        self._heat_row: FloatArray | None = None
        if uncertainty is not None:
            factor = prior_factor(uncertainty.covariance())
            fd = []
            for j, prior in enumerate(uncertainty.priors):
                if prior.std <= 0.0 or not np.any(factor[j]):
                    continue
                if prior.name == self.HEAT_SCALE:
                    self._heat_row = factor[j].copy()
                    continue
                delta = p.fd_delta_sigma * prior.std
                values = {prior.name: BY_NAME[prior.name].start + delta}
                fd.append((j, Model(apply(model.params, values)), delta))
            self._fd_models = tuple(fd)
        # Unmodelled heat into the coolant (a fraction of the wall heat entering the block
        # jacket: EGR cooler, heater, gearbox warmer): one more independent column of W.
        self._coolant_heat = 0.0
        if uncertainty is not None and uncertainty.coolant_heat.std > 0.0:
            self._coolant_heat = uncertainty.coolant_heat.std / self._capacity[BLOCK_JACKET]
            m, r0 = factor.shape
            extended = np.zeros((m + 1, r0 + 1))
            extended[:m, :r0] = factor
            extended[m, r0] = 1.0
            factor = extended
            if self._heat_row is not None:
                self._heat_row = np.append(self._heat_row, 0.0)
        self._factor = factor
        r = factor.shape[1]
        self._cov = ErrorCovariance(q_full, r, p.max_std_K, N_NODES)
        self._gl_fd = np.zeros((n, r))  # G L of the finite-difference parameters
        self._gl = np.zeros((n, r))  # G L of this step
        self._bias_full = np.zeros(n)
        self._h = np.zeros(n)
        self._h[p.measured_node] = 1.0
        self.theta = 0.0
        #: Mean square of the innovations, gated ones too [K^2] (first-order lag,
        #: innovation_time_s): how well the model tracks its sensor, kept across resets.
        self.innovation_ms_K2 = 0.0
        self._f: FloatArray | None = None
        self._f_age_s = math.inf
        self._regime: tuple[bool, bool] | None = None
        self.updates = 0
        self.rejected = 0
        self.linearisations = 0
        self.reset()

    @property
    def considers_parameters(self) -> bool:
        """True if the covariance carries the vehicle file's parameter uncertainty."""
        return self._factor.shape[1] > 0

    def reset(
        self, keep_heat_bias: bool = False, std_K: FloatArray | None = None, *, exact: bool = False
    ) -> None:
        """Forget the covariance (after a re-initialisation): the state is uncertain again.

        ``std_K`` (per node) replaces the default initial std where it is larger (a state
        started without knowing the engine's history is that uncertain); with ``exact`` it is
        the 1-sigma of each node's initial temperature as the caller knows it (a start plan).
        """
        p = self.params
        diag = np.full(self._n, p.initial_std_K**2)
        diag[RADIATOR] = (2.0 * p.initial_std_K) ** 2  # the radiator is far from the sensor
        if std_K is not None:
            std2 = np.square(np.asarray(std_K, dtype=np.float64))
            diag[:N_NODES] = std2 if exact else np.maximum(diag[:N_NODES], std2)
        if p.estimate_heat_bias:
            diag[N_NODES] = 0.1**2
            if not keep_heat_bias:
                self.theta = 0.0
        self._cov.reset(diag)
        self._f = None

    @property
    def std_K(self) -> FloatArray:
        """Standard deviation of each node temperature as the filter sees it (noise part)."""
        return np.sqrt(self._cov.noise_variance(list(range(N_NODES))))

    def variance(self, nodes: list[int]) -> FloatArray:
        """Total variance [K^2] of the nodes: the filter's own plus the parameters' part."""
        return self._cov.variance(nodes)

    def step(
        self, state: State, inputs: Inputs, dt_s: float, measured_K: float | None
    ) -> ObserverStep:
        """Predict with the model, then correct with ``measured_K`` if given and consistent."""
        p = self.params
        new, info = self.model.step(state, inputs, dt_s)
        x1 = new.x.copy()
        n = N_NODES
        bias = p.estimate_heat_bias
        bias_dx = (dt_s * info.wall_heat_W) * self._split_per_C
        if bias and self.theta != 0.0:
            x1[:n] += self.theta * bias_dx
        regime = (bool(inputs.engine_running), info.mdot_coolant_kg_s > 1e-4)
        self._f_age_s += dt_s
        if self._f is None or regime != self._regime or self._f_age_s >= p.relinearise_s:
            self._f = self._jacobian(state, inputs, dt_s, new)
            if self._fd_models:
                self._parameter_jacobian(state, inputs, dt_s, new)
            self._regime = regime
            self._f_age_s = 0.0
        f = self._f
        if bias:
            f[:n, n] = bias_dx  # d x1 / d theta at the current wall heat
        gl = None
        if self.considers_parameters:
            gl = self._gl
            if self._heat_row is not None:
                self._bias_full[:n] = bias_dx  # d x1 / d heat_input_scale, this step
                np.multiply(self._bias_full[:, None], self._heat_row[None, :], out=gl)
                gl += self._gl_fd
            else:
                gl[:] = self._gl_fd
            if self._coolant_heat:
                gl[BLOCK_JACKET, -1] = self._coolant_heat * dt_s * info.wall_heat_W
        cov = self._cov
        cov.predict(f, dt_s, gl)
        m = p.measured_node
        predicted = float(x1[m])
        innovation = math.nan
        corrected = False
        correction_J = 0.0
        if measured_K is not None and math.isfinite(measured_K):
            innovation = measured_K - predicted
            s = float(cov.p[m, m]) + p.measurement_std_K**2
            if innovation * innovation <= p.innovation_gate_sigma**2 * s:
                gain = cov.update(m, s)
                dx = gain * innovation
                x1[:n] += dx[:n]
                correction_J = float(self._capacity @ dx[:n])
                if bias:
                    lim = p.heat_bias_limit
                    self.theta = min(max(self.theta + float(dx[n]), -lim), lim)
                corrected = True
                self.updates += 1
            else:
                self.rejected += 1
            # Every innovation counts, the gated ones too: a model held off its sensor by a
            # covariance too small to accept the correction is exactly what this term is for.
            a = min(dt_s / p.innovation_time_s, 1.0)
            self.innovation_ms_K2 += a * (innovation * innovation - self.innovation_ms_K2)
        if not corrected or self.updates % 64 == 0:
            cov.condition()
        out = State(x1, new.pellet_K, new.opening, new.fan_on)
        return ObserverStep(out, info, predicted, innovation, corrected, correction_J, self.theta)

    def _jacobian(self, state: State, inputs: Inputs, dt_s: float, base: State) -> FloatArray:
        """d x1 / d x0 of the node temperatures by forward differences of Model.step."""
        d = self.params.fd_delta_K
        f = np.eye(self._n)
        x0 = state.x
        for j in range(N_NODES):
            x = x0.copy()
            x[j] += d
            moved, _ = self.model.step(
                State(x, state.pellet_K, state.opening, state.fan_on), inputs, dt_s
            )
            f[:N_NODES, j] = (moved.x[:N_NODES] - base.x[:N_NODES]) / d
        self.linearisations += 1
        return f

    def _parameter_jacobian(self, state: State, inputs: Inputs, dt_s: float, base: State) -> None:
        """G L of the finite-difference parameters: d x1 / d p_j from the perturbed models."""
        gl = self._gl_fd
        gl[:] = 0.0
        x0 = base.x[:N_NODES]
        for j, model, delta in self._fd_models:
            moved, _ = model.step(state, inputs, dt_s)
            column = (moved.x[:N_NODES] - x0) / delta
            gl[:N_NODES] += column[:, None] * self._factor[j][None, :]


def reinitialise(state: State | None, temp_K: float) -> State:
    """A state re-initialised from a trusted coolant temperature ``temp_K``.

    A finite state keeps its shape: every engine node (metal, coolant, oil) moves by the
    measured node's error, so the metal stays hotter than the coolant by what the model knew;
    the radiator keeps its own temperature. Otherwise every node starts at ``temp_K``.
    """
    if state is None or not np.all(np.isfinite(state.x)):
        return State.uniform(temp_K)
    temps = state.temps_K.copy()
    delta = temp_K - float(temps[ENGINE_OUTLET])
    engine = np.ones(N_NODES, dtype=bool)
    engine[RADIATOR] = False
    temps[engine] += delta
    pellet = state.pellet_K + delta if math.isfinite(state.pellet_K) else temp_K
    return State.from_temps(temps, pellet, state.opening, state.fan_on)


def hot_state(model: Model, temp_K: float, inputs: Inputs, soak_s: float = 60.0) -> State:
    """A state from scratch that errs hot: every engine node at ``temp_K`` or above it.

    From a uniform state the model runs ``soak_s`` at ``inputs`` (give the fallback operating
    point, full load): the metal then stands above the coolant by about its full-load
    difference (the valve bridge some 150 K). Each node keeps that difference where it is
    positive and sits at ``temp_K`` otherwise; the thermostat starts closed.
    """
    state = State.uniform(temp_K)
    steps = max(1, round(soak_s / 2.0))
    for _ in range(steps):
        state, _ = model.step(state, inputs, soak_s / steps)
    temps = state.temps_K
    if not np.all(np.isfinite(temps)):
        return State.uniform(temp_K)
    offsets = np.maximum(temps - float(temps[ENGINE_OUTLET]), 0.0)
    offsets[RADIATOR] = 0.0
    return State.from_temps(temp_K + offsets, temp_K, 0.0, False)
