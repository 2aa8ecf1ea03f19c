"""Whether each published virtual temperature has converged: its 1-sigma against a limit.

One rule for every output and every cause of uncertainty (a start from a guess, a
re-initialisation, an open-loop phase): an output whose sigma is above its limit is
published Degraded at best; at or below it the supervision's mode decides. A sigma that is
not known (None, NaN) is not below any limit. The sigma comes from the service (today the
observer's covariance of the output's node); the limits are per output, in kelvin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["DEFAULT_SIGMA_LIMITS", "OutputConvergence", "OutputSigma", "SigmaLimits"]


@dataclass(frozen=True, slots=True)
class OutputSigma:
    """1-sigma uncertainty of each qualified output [K] (fields as in ``Qualifiers``)."""

    stagnant_coolant: float
    valve_bridge: float
    coolant_engine_out_model: float


@dataclass(frozen=True, slots=True)
class OutputConvergence:
    """Per qualified output: True when its sigma is within its limit."""

    stagnant_coolant: bool
    valve_bridge: bool
    coolant_engine_out_model: bool

    @property
    def all(self) -> bool:
        return self.stagnant_coolant and self.valve_bridge and self.coolant_engine_out_model


NOT_CONVERGED = OutputConvergence(False, False, False)


@dataclass(frozen=True, slots=True)
class SigmaLimits:
    """The largest 1-sigma [K] at which an output may be published Valid.

    The service takes them from the vehicle file (``[uncertainty.limits_K]``). These defaults
    stand where no vehicle says: the valve bridge at the uncalibrated model's own accuracy
    aim (a 2-sigma band of 25 K), so that a start is over once what is left of its initial
    guess is no larger than the model's own error; the stagnant coolant at 3 K, about the
    model's coolant error uncalibrated; the engine-out coolant model, which the sensor
    corrects directly, at 2 K (twice the sensor's tolerance).
    """

    stagnant_coolant_K: float = 3.0
    valve_bridge_K: float = 12.5
    coolant_engine_out_model_K: float = 2.0

    def converged(self, sigma: OutputSigma | None) -> OutputConvergence:
        """The verdict for ``sigma`` (None: nothing known yet, nothing converged)."""
        if sigma is None:
            return NOT_CONVERGED
        return OutputConvergence(
            _within(sigma.stagnant_coolant, self.stagnant_coolant_K),
            _within(sigma.valve_bridge, self.valve_bridge_K),
            _within(sigma.coolant_engine_out_model, self.coolant_engine_out_model_K),
        )


DEFAULT_SIGMA_LIMITS = SigmaLimits()


def _within(sigma: float, limit: float) -> bool:
    return math.isfinite(sigma) and sigma <= limit
