"""Checks on a reference channel before it is scored: what is not a measurement is excluded.

Each rule flags samples of one table column; flagged samples are never scored, and the report
says how many and why. The rules (thresholds below, each with its reason):

- ``gap``: no value (empty cell, NaN).
- ``out_of_range``: outside -50..400 degC, no engine temperature a bench measures; an open
  thermocouple reads at the amplifier's burn-out level (type K: +1372 degC full scale).
- ``stuck``: the same value to the last digit for at least STUCK_S while the engine's
  operating point or the coolant moved: a live sensor with 0.1 K resolution flickers, a frozen
  DAQ channel or an open circuit held at a constant does not.
- ``jump``: a step of more than JUMP_K from one sample to the next with the operating point
  steady around it (no load step that could move the metal), and every sample after it until
  a step back of similar size: an offset from a moved junction or a contact change.
- ``lag``: the whole channel, when it lags an independent signal of the same origin by more
  than its limit (peak of the cross-correlation of the first differences): the truth when
  the table has one (limit MAX_LAG_TRUTH_S), else the production coolant sensor of the same
  table (limit MAX_LAG_S; the valve bridge and the jacket coolant follow the engine-out coolant
  within 0-2 s on the test plant's routes, 23-27 s when logged 25 s late). Never against the
  published value: the model's own dynamics would be taken for the sensor's. The oil responds
  minutes after the coolant, so without a truth its lag is not checked (the report says so).
  A sheathed thermocouple lags by 1-2 s, a loose one in an oversized hole by tens of seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

RANGE_DEGC = (-50.0, 400.0)
STUCK_S = 20.0
JUMP_K = 5.0
#: The operating point counts as steady around a step when, within STEADY_WINDOW_S either side,
#: engine speed moved less than 150 rpm, BMEP less than 1 bar, and running did not change.
STEADY_WINDOW_S = 5.0
MAX_LAG_S = 10.0
MAX_LAG_TRUTH_S = 8.0  # healthy channels: 1-4 s behind the truth on the plant's routes
LAG_SEARCH_S = 120.0


@dataclass(frozen=True)
class Flag:
    column: str
    reason: str  # gap, out_of_range, stuck, jump, lag
    samples: int
    first_s: float
    last_s: float
    detail: str = ""


@dataclass(frozen=True)
class Context:
    """The table's operating point, to tell a sensor fault from the engine moving."""

    time_s: FloatArray
    engine_speed_rpm: FloatArray
    bmep_bar: FloatArray
    engine_running: FloatArray
    coolant_degC: FloatArray | None


def _runs(mask: BoolArray) -> list[tuple[int, int]]:
    """[start, stop) index ranges where mask is True."""
    d = np.diff(np.r_[0, mask.astype(np.int8), 0])
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def _flag(column: str, reason: str, mask: BoolArray, t: FloatArray, detail: str = "") -> Flag:
    idx = np.flatnonzero(mask)
    return Flag(column, reason, int(idx.size), float(t[idx[0]]), float(t[idx[-1]]), detail)


def _moving(ctx: Context, i0: int, i1: int) -> bool:
    sl = slice(i0, i1)
    moved = np.ptp(ctx.engine_speed_rpm[sl]) >= 150.0 or np.ptp(ctx.bmep_bar[sl]) >= 1.0
    moved = moved or np.ptp(ctx.engine_running[sl]) > 0
    if ctx.coolant_degC is not None:
        c = ctx.coolant_degC[sl]
        c = c[np.isfinite(c)]
        moved = moved or (c.size > 1 and np.ptp(c) >= 1.0)
    return bool(moved)


def check_reference(column: str, values: FloatArray, ctx: Context) -> tuple[BoolArray, list[Flag]]:
    """The usable samples of a reference channel and the flags on the others (lag excepted:
    see :func:`lag_s`)."""
    t = ctx.time_s
    y = np.asarray(values, dtype=np.float64)
    flags: list[Flag] = []
    bad = np.zeros(len(y), dtype=bool)
    gap = ~np.isfinite(y)
    if gap.any():
        flags.append(_flag(column, "gap", gap, t))
    lo, hi = RANGE_DEGC
    out = ~gap & ((y < lo) | (y > hi))
    if out.any():
        flags.append(_flag(column, "out_of_range", out, t, f"outside {lo:g}..{hi:g} degC"))
    bad |= gap | out
    # stuck: runs of one exact value
    same = np.r_[False, (y[1:] == y[:-1]) & ~bad[1:] & ~bad[:-1]]
    stuck = np.zeros(len(y), dtype=bool)
    for i0, i1 in _runs(same):
        start = i0 - 1
        if t[i1 - 1] - t[start] >= STUCK_S and _moving(ctx, start, i1):
            stuck[start:i1] = True
    if stuck.any():
        flags.append(_flag(column, "stuck", stuck, t, f">= {STUCK_S:g} s at one value"))
    bad |= stuck
    jump = _jumps(y, bad, ctx)
    if jump.any():
        flags.append(_flag(column, "jump", jump, t, f"step > {JUMP_K:g} K, operating point steady"))
    bad |= jump
    return ~bad, flags


def _jumps(y: FloatArray, bad: BoolArray, ctx: Context) -> BoolArray:
    t = ctx.time_s
    out = np.zeros(len(y), dtype=bool)
    steps = np.r_[0.0, np.diff(y)]
    cand = np.flatnonzero((np.abs(steps) > JUMP_K) & ~bad & ~np.r_[True, bad[:-1]])
    open_at, size = -1, 0.0
    for i in cand:
        lo = np.searchsorted(t, t[i] - STEADY_WINDOW_S)
        hi = np.searchsorted(t, t[i] + STEADY_WINDOW_S, side="right")
        if _moving(
            Context(t, ctx.engine_speed_rpm, ctx.bmep_bar, ctx.engine_running, None), lo, hi
        ):
            continue
        if open_at < 0:
            open_at, size = int(i), float(steps[i])
        elif np.sign(steps[i]) != np.sign(size) and abs(abs(steps[i]) - abs(size)) <= 0.3 * abs(
            size
        ):
            out[open_at:i] = True
            open_at = -1
    if open_at >= 0:
        out[open_at:] = True
    return out


def lag_s(time_s: FloatArray, reference: FloatArray, leader: FloatArray) -> float | None:
    """Delay of ``reference`` behind ``leader`` [s] from the peak of the cross-correlation of
    their first differences (both on ``time_s``, about uniform), None when too little moves."""
    published = leader
    ok = np.isfinite(reference) & np.isfinite(published)
    if ok.sum() < 60:
        return None
    dt = float(np.median(np.diff(time_s)))
    r = np.interp(time_s, time_s[ok], reference[ok])
    p = np.interp(time_s, time_s[ok], published[ok])
    dr, dp = np.diff(r), np.diff(p)
    dr, dp = dr - dr.mean(), dp - dp.mean()
    if np.std(dr) == 0 or np.std(dp) == 0:
        return None
    max_k = min(int(LAG_SEARCH_S / dt), len(dr) // 4)
    corr = np.correlate(dr, dp[: len(dp) - max_k] if max_k else dp, mode="valid")[: max_k + 1]
    return float(np.argmax(corr) * dt)
