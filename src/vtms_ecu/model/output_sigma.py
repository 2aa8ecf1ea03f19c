"""The 1-sigma of each published virtual temperature: the observer's total variance of its node
plus the vehicle file's model-structure error (docs/sigma.md).

    sigma_i^2 = P_ii + |W_i|^2 + std_K_i^2 + (lead_fraction_i * (T_i - T_engine_out))^2

P + W W' is the observer's error covariance with the parameters' part (model/covariance.py);
the structure term is what remains when every parameter is right, part constant, part
proportional to the output's lead over the engine-out coolant the sensor holds (the heat
through the path the network lumps). Fixed arrays, no allocation but the result.
"""

from __future__ import annotations

import math

import numpy as np

from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.observer import Observer
from vtms_ecu.model.params import ENGINE_OUTLET
from vtms_ecu.model.uncertainty import OUTPUT_NODES, OUTPUTS, Uncertainty

__all__ = ["OutputSigma"]


class OutputSigma:
    """Per-output sigma from an observer and the state it estimated (OUTPUTS order)."""

    def __init__(self, uncertainty: Uncertainty) -> None:
        by_name = {s.output: s for s in uncertainty.structure}
        self._nodes = list(OUTPUT_NODES)
        self._std2 = np.array([by_name[name].std_K ** 2 for name in OUTPUTS])
        self._fraction = np.array([by_name[name].lead_fraction for name in OUTPUTS])
        self._lead = np.empty(len(OUTPUTS))

    def structure_K(self, temps_K: FloatArray) -> FloatArray:
        """The structure term of each output at these node temperatures [K]."""
        lead = self._lead
        np.subtract(temps_K[self._nodes], temps_K[ENGINE_OUTLET], out=lead)
        lead *= self._fraction
        out: FloatArray = np.sqrt(self._std2 + lead * lead)
        return out

    def sigmas_K(self, observer: Observer, temps_K: FloatArray) -> list[float]:
        """1-sigma of each output [K]; NaN where the covariance is not finite."""
        lead = self._lead
        np.subtract(temps_K[self._nodes], temps_K[ENGINE_OUTLET], out=lead)
        lead *= self._fraction
        total = observer.variance(self._nodes)
        total += self._std2
        total += lead * lead
        return [math.sqrt(v) if v >= 0.0 else math.nan for v in total.tolist()]
