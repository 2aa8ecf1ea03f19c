"""The 1-sigma of each published virtual temperature: the observer's total variance of its node
plus the vehicle file's model-structure error (model/uncertainty.py, docs/sigma.md).

    sigma_i^2 = P_ii + |W_i|^2                                    (observer, parameters)
              + std_K_i^2 + (lead_fraction_i * |T_lead_i - T_engine_out|)^2
              + (lag_s_i * |r_i|)^2 + (innovation_fraction_i * rms_innovation)^2   (structure)

P + W W' is the observer's error covariance with the parameters' part (model/covariance.py).
r_i is the node's rate of change, dT/dt averaged with a first-order lag of RATE_TIME_S (the
observer's corrections enter it only as they move the node). Fixed arrays: per step no
allocation but the small result.
"""

from __future__ import annotations

import math

from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.observer import Observer
from vtms_ecu.model.params import ENGINE_OUTLET
from vtms_ecu.model.uncertainty import OUTPUT_NODES, OUTPUTS, Uncertainty

__all__ = ["RATE_TIME_S", "OutputSigma"]

#: Time constant of the mean rate of change the lag term uses [s].
RATE_TIME_S = 10.0


class OutputSigma:
    """Per-output sigma from an observer and the state it estimated (OUTPUTS order).

    Call :meth:`sigmas_K` once per step with the step's ``dt_s`` (0: a new state, e.g. a
    start or re-initialisation: the mean rate starts again from zero). Four outputs: plain
    floats are cheaper than numpy here.
    """

    def __init__(self, uncertainty: Uncertainty) -> None:
        by_name = {s.output: s for s in uncertainty.structure}
        node_of = dict(zip(OUTPUTS, OUTPUT_NODES, strict=True))
        self._nodes = list(OUTPUT_NODES)
        self._terms = tuple(
            (
                node_of[name],
                node_of[by_name[name].lead_output],
                by_name[name].std_K ** 2,
                by_name[name].lead_fraction,
                by_name[name].lag_s,
                by_name[name].innovation_fraction ** 2,
            )
            for name in OUTPUTS
        )
        self.rate_K_per_s = [0.0] * len(OUTPUTS)
        self._prev: list[float] | None = None

    def structure_K(self, temps_K: FloatArray) -> list[float]:
        """The structure term of each output at these temperatures and the current rate [K]."""
        return [math.sqrt(v) for v in self._structure_var(temps_K.tolist(), 0.0)]

    def _structure_var(self, temps: list[float], innovation_ms_K2: float) -> list[float]:
        out = temps[ENGINE_OUTLET]
        var = []
        for (_node, lead_node, std2, fraction, lag_s, innov2), rate in zip(
            self._terms, self.rate_K_per_s, strict=True
        ):
            lead = fraction * (temps[lead_node] - out)
            lagged = lag_s * rate
            var.append(std2 + lead * lead + lagged * lagged + innov2 * innovation_ms_K2)
        return var

    def _follow(self, temps: list[float], dt_s: float) -> None:
        now = [temps[t[0]] for t in self._terms]
        prev = self._prev
        if prev is not None and dt_s > 0.0:
            a = min(dt_s / RATE_TIME_S, 1.0)
            self.rate_K_per_s = [
                r + a * ((x - x0) / dt_s - r)
                for r, x, x0 in zip(self.rate_K_per_s, now, prev, strict=True)
            ]
        elif dt_s <= 0.0:
            self.rate_K_per_s = [0.0] * len(now)
        self._prev = now

    def sigmas_K(self, observer: Observer, temps_K: FloatArray, dt_s: float) -> list[float]:
        """1-sigma of each output [K] after a step of ``dt_s``; NaN where not finite."""
        temps = temps_K.tolist()
        self._follow(temps, dt_s)
        noise = observer.variance(self._nodes).tolist()
        return [
            math.sqrt(v) if v >= 0.0 else math.nan
            for v in map(
                float.__add__, noise, self._structure_var(temps, observer.innovation_ms_K2)
            )
        ]
