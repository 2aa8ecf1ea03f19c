"""The uncertainty rule: an output may be Valid only while its published 1-sigma is within its
limit (the vehicle file's ``[uncertainty.limits_K]``); above it, or without a sigma, the output
is at least Degraded.

The sigma comes in as data (:class:`OutputSigmas`, computed by the service from the observer's
covariance, the parameters' part and the structure error: docs/sigma.md). The same rule says
when an output has converged after a start: its sigma is within its limit.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

from vtms_ecu.canio.faults import Qualifier
from vtms_ecu.supervision.verdicts import Qualifiers

__all__ = ["NOT_AVAILABLE", "OutputSigmas", "SigmaRule"]


class OutputSigmas(NamedTuple):
    """1-sigma [K] of each published virtual temperature (Qualifiers' fields); NaN: none."""

    stagnant_coolant: float
    valve_bridge: float
    coolant_engine_out_model: float
    oil: float


#: No sigma for any output (before the model runs).
NOT_AVAILABLE = OutputSigmas(math.nan, math.nan, math.nan, math.nan)


@dataclass(frozen=True, slots=True)
class SigmaRule:
    """``sigma <= limit``: the output may keep the qualifier of the mode; else at least
    Degraded (a NaN sigma is never within its limit)."""

    limits_K: OutputSigmas

    @classmethod
    def from_limits(cls, limits_K: Mapping[str, float]) -> SigmaRule:
        """From output name -> limit [K] (``Uncertainty.limits_K``)."""
        return cls(OutputSigmas(*(float(limits_K[name]) for name in OutputSigmas._fields)))

    def within(self, sigmas: OutputSigmas) -> tuple[bool, ...]:
        """Per output (OutputSigmas order): is its sigma within its limit (converged)?"""
        return tuple(s <= lim for s, lim in zip(sigmas, self.limits_K, strict=True))

    def qualifier(self, base: Qualifier, sigma_K: float, limit_K: float) -> Qualifier:
        """The qualifier of one output whose mode gives ``base``."""
        if base is Qualifier.VALID and not sigma_K <= limit_K:
            return Qualifier.DEGRADED
        return base

    def qualifiers(
        self, base: tuple[Qualifier, Qualifier, Qualifier, Qualifier], sigmas: OutputSigmas | None
    ) -> Qualifiers:
        """The qualifiers of the outputs whose mode gives ``base`` (None: no sigma yet).

        :meth:`qualifier` for each output, spelt out: this runs twice per tick."""
        s0, s1, s2, s3 = NOT_AVAILABLE if sigmas is None else sigmas
        l0, l1, l2, l3 = self.limits_K
        q0, q1, q2, q3 = base
        valid, degraded = Qualifier.VALID, Qualifier.DEGRADED
        return Qualifiers(
            degraded if q0 is valid and not s0 <= l0 else q0,
            degraded if q1 is valid and not s1 <= l1 else q1,
            degraded if q2 is valid and not s2 <= l2 else q2,
            degraded if q3 is valid and not s3 <= l3 else q3,
        )
