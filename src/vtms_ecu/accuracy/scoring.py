"""Errors of published virtual temperatures against a reference, by phase and qualifier.

The error is published - reference at each publish tick (the reference interpolated linearly
between two usable samples, never across a flagged one or a gap longer than MAX_SPAN_S).
Ticks published NotAvailable (qualifier 3) are not scored. Sigma figures need the published
1-sigma (``<Output>Sigma``); without it they are None, never estimated here.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .checks import BoolArray, FloatArray

PHASES = ("all", "warm_up", "hot", "engine_off")
QUALIFIERS = ("all", "0", "1", "2")  # "all": every scored tick (qualifier 0-2, or no qualifier)
MAX_SPAN_S = 5.0


@dataclass(frozen=True)
class Metrics:
    n: int
    rmse_K: float | None
    max_abs_K: float | None
    bias_K: float | None
    within_2sigma: float | None  # share of ticks with |error| <= 2 sigma
    median_band_K: float | None = None  # median of the published 2 sigma over the ticks

    @classmethod
    def of(cls, err: FloatArray, sigma: FloatArray | None) -> Metrics:
        if err.size == 0:
            return cls(0, None, None, None, None)
        within = None if sigma is None else float(np.mean(np.abs(err) <= 2.0 * sigma))
        band = None if sigma is None else float(np.median(2.0 * sigma))
        return cls(
            int(err.size),
            float(np.sqrt(np.mean(err**2))),
            float(np.max(np.abs(err))),
            float(np.mean(err)),
            within,
            band,
        )

    def as_dict(self) -> dict[str, float | int | None]:
        return asdict(self)


def at_ticks(
    ref_t: FloatArray, ref: FloatArray, usable: BoolArray, tick_t: FloatArray
) -> FloatArray:
    """The reference at the tick times: linear between the two table samples around a tick
    when both are usable and at most MAX_SPAN_S apart (or a usable sample at the tick); NaN
    elsewhere, so nothing is interpolated across a flagged sample or a gap."""
    ok = usable & np.isfinite(ref)
    out = np.full(len(tick_t), np.nan)
    if ok.sum() == 0 or len(ref_t) < 2:
        return out
    i = np.searchsorted(ref_t, tick_t, side="right") - 1  # the sample at or before the tick
    ic = np.clip(i, 0, len(ref_t) - 2)
    exact = (i >= 0) & (i < len(ref_t)) & np.isclose(ref_t[np.clip(i, 0, len(ref_t) - 1)], tick_t)
    exact &= ok[np.clip(i, 0, len(ref_t) - 1)]
    inside = (i >= 0) & (i < len(ref_t) - 1)
    bracket = inside & ok[ic] & ok[ic + 1] & (ref_t[ic + 1] - ref_t[ic] <= MAX_SPAN_S)
    good = exact | bracket
    out[good] = np.interp(tick_t[good], ref_t[ok], ref[ok])
    return out


def phases(
    tick_t: FloatArray, running: FloatArray, coolant_degC: FloatArray, opening_degC: float
) -> dict[str, BoolArray]:
    """Warm-up: running, before the coolant first reaches the thermostat's opening
    temperature; hot: running after it; engine off: not running."""
    on = running > 0.5
    reached = np.flatnonzero(np.isfinite(coolant_degC) & (coolant_degC >= opening_degC))
    t_open = tick_t[reached[0]] if reached.size else np.inf
    return {
        "all": np.ones(len(tick_t), dtype=bool),
        "warm_up": on & (tick_t < t_open),
        "hot": on & (tick_t >= t_open),
        "engine_off": ~on,
    }


def score(
    err: FloatArray,
    sigma: FloatArray | None,
    qualifier: FloatArray | None,
    phase_masks: dict[str, BoolArray],
) -> dict[str, object]:
    """Metrics per phase and qualifier, the qualifier shares and the Valid ticks beyond 3 sigma.

    ``err`` is NaN where nothing is scored."""
    scored = np.isfinite(err)
    if qualifier is not None:
        scored &= qualifier != 3
    by_phase: dict[str, dict[str, object]] = {}
    for phase, mask in phase_masks.items():
        row: dict[str, object] = {}
        for q in QUALIFIERS:
            if q != "all" and qualifier is None:
                row[q] = None
                continue
            sel = scored & mask & (True if q == "all" else qualifier == int(q))  # type: ignore[operator]
            row[q] = Metrics.of(err[sel], None if sigma is None else sigma[sel]).as_dict()
        by_phase[phase] = row
    judged = None  # the ticks published Valid or Degraded (qualifier 0 or 1), all phases
    if qualifier is not None:
        sel = scored & (qualifier <= 1)
        judged = Metrics.of(err[sel], None if sigma is None else sigma[sel]).as_dict()
    beyond = None
    if sigma is not None and qualifier is not None:
        valid = scored & (qualifier == 0)
        beyond = float(np.mean(np.abs(err[valid]) > 3.0 * sigma[valid])) if valid.any() else None
    return {
        "scored_ticks": int(scored.sum()),
        "phases": by_phase,
        "qualifier_0_1": judged,
        "valid_beyond_3sigma": beyond,
    }


def qualifier_shares(qualifier: FloatArray | None) -> dict[str, float] | None:
    if qualifier is None or len(qualifier) == 0:
        return None
    return {str(q): float(np.mean(qualifier == q)) for q in range(4)}
