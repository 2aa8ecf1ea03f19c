"""The measured channels of a calibration: the node each one sees, its sensor, and its checks.

A production coolant or oil sensor and a thermocouple in the valve bridge are different
instruments: each channel has its own white noise (estimated from the data unless stated) and
its own first-order lag (stated; the model is compared through a sensor of that time
constant). Reference channels (every channel but the production sensors: head thermocouples
on a test bed, `--channel-map`) are checked before they are fitted; a stretch that is missing,
stuck (an open thermocouple reads a constant), jumps (a broken junction) or lags far behind
the model is excluded from the fit and listed in the report, never fitted silently.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vtms_ecu.calibration.data import CHANNELS, Recording
from vtms_ecu.errors import ConfigError
from vtms_ecu.model.effects import first_order_lag
from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.params import NODES, SOLIDS

#: The production sensors: what a vehicle logs; every other channel is a reference channel.
PRODUCTION = ("coolant_engine_out_degC", "coolant_radiator_out_degC", "oil_temp_degC")

#: Stated first-order time constants [s] of the known channels. The production coolant sensor
#: keeps 0 (its lag is the `sensor_lag` effect's to find); a sheathed 1.5 mm thermocouple
#: pressed into a drilled hole in aluminium answers in 0.5-2 s, one in the stagnant jacket
#: coolant in 2-4 s.
DEFAULT_TAU_S: Mapping[str, float] = {
    "coolant_engine_out_degC": 0.0,
    "coolant_radiator_out_degC": 0.0,
    "oil_temp_degC": 0.0,
    "valve_bridge_degC": 1.0,
    "head_jacket_coolant_degC": 3.0,
}
METAL_TAU_S = 1.0  # a thermocouple of `--channel-map` in a solid node
FLUID_TAU_S = 3.0  # and in a coolant or oil node
#: The least noise [K] a channel is weighted with: a 0.1 K quantum's 0.03 K rms and a little.
NOISE_FLOOR_K = 0.03


@dataclass(frozen=True)
class Sensor:
    """How one measured channel sees its node: white noise, first-order lag, and why."""

    channel: str
    node: str
    noise_K: float
    tau_s: float
    source: str

    @property
    def reference(self) -> bool:
        return self.channel not in PRODUCTION

    def as_dict(self) -> dict[str, Any]:
        return {"channel": self.channel, "node": self.node, "noise_K": round(self.noise_K, 4),
                "tau_s": self.tau_s, "source": self.source}  # fmt: skip


def parse_channel_map(items: Sequence[str]) -> dict[str, str]:
    """`COLUMN=NODE` pairs of the command line -> {column: node}; a bad one is a ConfigError."""
    out: dict[str, str] = {}
    for item in items:
        column, sep, node = item.partition("=")
        column, node = column.strip(), node.strip()
        if not sep or not column or not node:
            raise ConfigError(f"--channel-map: {item!r} is not COLUMN=NODE")
        if node not in NODES:
            raise ConfigError(
                f"--channel-map: unknown node {node!r} in {item!r} (nodes: {', '.join(NODES)})"
            )
        if column in out or (column in CHANNELS and CHANNELS[column] != node):
            raise ConfigError(f"--channel-map: column {column!r} is mapped twice")
        if not column.endswith("_degC"):
            raise ConfigError(f"--channel-map: {column!r} must be a temperature column (*_degC)")
        out[column] = node
    return out


def parse_channel_values(
    items: Sequence[str], option: str, lo: float, hi: float
) -> dict[str, float]:
    """`CHANNEL=VALUE` pairs (a stated lag or noise) -> {channel: value}."""
    out: dict[str, float] = {}
    for item in items:
        ch, sep, raw = item.partition("=")
        try:
            value = float(raw)
        except ValueError:
            value = math.nan
        if not sep or not ch.strip() or not lo <= value <= hi:
            raise ConfigError(f"{option}: {item!r} is not CHANNEL=VALUE with VALUE in [{lo}, {hi}]")
        out[ch.strip()] = value
    return out


def estimate_noise_K(values: FloatArray) -> float:
    """White noise of a channel from its second differences (robust: the median absolute).

    For white noise of sigma s, x[i+1] - 2 x[i] + x[i-1] has sigma s sqrt(6); a smooth
    temperature contributes next to nothing at a 1-10 s sample spacing, and the median keeps
    load steps out.
    """
    y = np.asarray(values, dtype=np.float64)
    y = y[np.isfinite(y)]
    if y.size < 5:
        return NOISE_FLOOR_K
    d2 = y[2:] - 2.0 * y[1:-1] + y[:-2]
    mad = float(np.median(np.abs(d2 - np.median(d2))))
    return max(1.4826 * mad / math.sqrt(6.0), NOISE_FLOOR_K)


def sensors_for(
    recs: Sequence[Recording],
    channels: Sequence[str],
    nodes: Mapping[str, str],
    tau_s: Mapping[str, float] | None = None,
    noise_K: Mapping[str, float] | None = None,
) -> dict[str, Sensor]:
    """Each channel's sensor: its node, its stated lag, its stated or estimated noise."""
    out = {}
    for ch in channels:
        node = nodes[ch]
        if tau_s and ch in tau_s:
            tau, tau_src = tau_s[ch], "lag stated (--sensor-lag)"
        elif ch in DEFAULT_TAU_S:
            tau, tau_src = DEFAULT_TAU_S[ch], "lag of the channel's kind"
        else:
            tau = METAL_TAU_S if node in SOLIDS else FLUID_TAU_S
            tau_src = "lag of a thermocouple in " + ("metal" if node in SOLIDS else "fluid")
        if noise_K and ch in noise_K:
            noise, noise_src = noise_K[ch], "noise stated (--sensor-noise)"
        else:
            est = [estimate_noise_K(r.measured_K[ch]) for r in recs if ch in r.measured_K]
            noise = float(np.median(est)) if est else NOISE_FLOOR_K
            noise_src = "noise estimated from the second differences"
        out[ch] = Sensor(ch, node, noise, tau, f"{noise_src}; {tau_src}")
    return out


def sensor_response(time_s: FloatArray, temp_K: FloatArray, tau_s: float) -> FloatArray:
    """The reading of a first-order sensor of time constant tau_s that starts at the input."""
    if tau_s <= 0.0:
        return temp_K
    dt = np.diff(time_s)
    if dt.size and float(dt.max() - dt.min()) <= 1e-9 * float(dt.max()):
        from scipy.signal import lfilter

        # The exact response to a piecewise-linear input on a uniform grid, as a linear filter
        # (the same recursion as effects.first_order_lag).
        h = float(dt[0])
        a = math.exp(-h / tau_s)
        c = tau_s / h * (1.0 - a)
        u = np.asarray(temp_K, dtype=np.float64)
        y, _ = lfilter([1.0 - c, c - a], [1.0, -a], u[1:], zi=[a * u[0] + (c - a) * u[0]])
        out: FloatArray = np.concatenate([u[:1], y])
        return out
    return first_order_lag(time_s, temp_K, tau_s)


# --- checks of the reference channels ---------------------------------------------------------

#: A reading held to the bit for this long [s] with the model's node moving is an open circuit
#: or a logger holding its last value; a live thermocouple's noise never repeats that long.
STUCK_S = 60.0
STUCK_MODEL_MOVE_K = 2.0
#: A step between two samples faster than this [K/s] (plus 6 noise sigmas) is a broken junction:
#: the valve bridge follows a load step at some 5 K/s, coolant far slower.
MAX_RATE_K_S = {"metal": 25.0, "fluid": 5.0}
#: A reading outside this range [degC] is no temperature of an engine's metal or fluids.
PLAUSIBLE_DEGC = (-45.0, 450.0)
#: A channel whose changes follow the model's node only this late [s] (beyond its stated lag,
#: and this factor of it) lags beyond its sensor: a thermocouple come loose from the metal.
MAX_EXTRA_LAG_S = 20.0
LAG_FACTOR = 4.0
LAGS_S = (0.0, 2.0, 5.0, 10.0, 20.0, 40.0, 80.0, 160.0)


@dataclass(frozen=True)
class Exclusion:
    """Samples of one channel of one recording left out of the fit, and why."""

    recording: str
    channel: str
    reason: str  # gap | stuck | jump | implausible | lag
    t0_s: float  # from the recording's start
    t1_s: float
    samples: int
    detail: str

    def as_dict(self) -> dict[str, Any]:
        return {"recording": self.recording, "channel": self.channel, "reason": self.reason,
                "t0_s": round(self.t0_s, 1), "t1_s": round(self.t1_s, 1),
                "samples": self.samples, "detail": self.detail}  # fmt: skip


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) index pairs of the True runs of a boolean array."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def check_channel(
    rec: Recording, sensor: Sensor, model_K: FloatArray | None
) -> tuple[np.ndarray, list[Exclusion]]:
    """The samples of one reference channel to exclude (a mask) and each stretch's reason.

    `model_K` is the model's node at the recording's times (the file's parameters), used to tell
    a held reading from a steady one and to measure a lag; None skips those two checks.
    """
    t = rec.trace.time_s - rec.trace.time_s[0]
    y = rec.measured_K[sensor.channel]
    bad = np.zeros(y.shape, dtype=bool)
    found: list[Exclusion] = []

    def note(reason: str, mask: np.ndarray, detail: str) -> None:
        new = mask & ~bad
        for a, b in _runs(new):
            found.append(Exclusion(rec.name, sensor.channel, reason, float(t[a]), float(t[b - 1]),
                                   b - a, detail))  # fmt: skip
        bad[new] = True

    note("gap", ~np.isfinite(y), "no reading")
    lo, hi = (v + 273.15 for v in PLAUSIBLE_DEGC)
    with np.errstate(invalid="ignore"):
        note(
            "implausible",
            (y < lo) | (y > hi),
            f"outside {PLAUSIBLE_DEGC[0]:g}..{PLAUSIBLE_DEGC[1]:g} degC",
        )
    # Jumps: a step beyond the channel's fastest physics, up to where the reading returns.
    kind = "metal" if sensor.node in SOLIDS else "fluid"
    note(
        "jump",
        _jumps(t, y, bad, MAX_RATE_K_S[kind], sensor.noise_K),
        f"step faster than {MAX_RATE_K_S[kind]:g} K/s",
    )
    # Stuck: bit-identical readings for STUCK_S while the model's node moves.
    same = np.zeros(y.shape, dtype=bool)
    same[1:] = np.diff(y) == 0.0
    for a, b in _runs(same):
        a -= 1  # the first reading of the run is part of it
        if t[b - 1] - t[a] < STUCK_S:
            continue
        moved = math.inf if model_K is None else float(np.ptp(model_K[a:b]))
        if moved >= STUCK_MODEL_MOVE_K:
            run = np.zeros(y.shape, dtype=bool)
            run[a:b] = True
            held = f"reads {y[a] - 273.15:.2f} degC unchanged for {t[b - 1] - t[a]:.0f} s"
            if model_K is not None:
                held += f" while the model's {sensor.node} moves {moved:.1f} K"
            note("stuck", run, held)
    if model_K is not None:
        lag = estimate_lag_s(t, np.where(bad, np.nan, y), model_K, sensor.tau_s)
        if lag is not None and lag > max(LAG_FACTOR * sensor.tau_s, sensor.tau_s + MAX_EXTRA_LAG_S):
            note(
                "lag",
                ~bad,
                f"follows the model's {sensor.node} about {lag:.0f} s late"
                f" (stated lag {sensor.tau_s:g} s)",
            )
    return bad, found


def _jumps(
    t: FloatArray, y: FloatArray, bad: np.ndarray, rate_K_s: float, noise_K: float
) -> np.ndarray:
    """The stretches after a step faster than the physics allows, until the reading steps back.

    A step between two good samples beyond rate x dt (plus 6 noise sigmas and half a kelvin)
    starts a bad stretch; it ends where a later step brings the reading back to within half
    the first step of where it was, else at the end of the recording.
    """
    mask = np.zeros(y.shape, dtype=bool)
    ok = np.flatnonzero(~bad)
    if ok.size < 3:
        return mask
    dy = np.diff(y[ok])
    limit = rate_K_s * np.maximum(np.diff(t[ok]), 1e-3) + 6.0 * noise_K + 0.5
    steps = np.flatnonzero(np.abs(dy) > limit)
    i = 0
    while i < steps.size:
        j = steps[i]
        before, size = y[ok[j]], abs(dy[j])
        end = ok.size
        for k in steps[i + 1 :]:
            if abs(y[ok[k + 1]] - before) <= 0.5 * size:
                end = k + 1
                break
        mask[ok[j + 1] : (ok[end] if end < ok.size else y.size)] = True
        i = int(np.searchsorted(steps, end))
    return mask


def estimate_lag_s(t: FloatArray, y: FloatArray, model_K: FloatArray, tau_s: float) -> float | None:
    """The first-order lag that best aligns the changes of a reading with the model's node.

    Compares rates (the amplitude of an uncalibrated model does not matter, only when things
    change): the lag of LAGS_S, added to the stated one, whose lagged model rate correlates best
    with the measured rate. None where the reading hardly moves (a steady point).
    """
    ok = np.isfinite(y)
    if ok.sum() < 30:
        return None
    tt, yy = t[ok], y[ok]
    grid = np.arange(tt[0], tt[-1], 5.0)
    if grid.size < 20:
        return None
    meas = np.gradient(np.interp(grid, tt, yy), grid)
    if float(np.std(meas)) < 0.02:
        return None
    best, best_c = None, -math.inf
    for extra in LAGS_S:
        lagged = sensor_response(t, model_K, tau_s + extra)
        rate = np.gradient(np.interp(grid, t, lagged), grid)
        if float(np.std(rate)) <= 0.0:
            continue
        c = float(np.corrcoef(rate, meas)[0, 1])
        if c > best_c:
            best, best_c = tau_s + extra, c
    return best


def screen_reference(
    recs: Sequence[Recording],
    sensors: Mapping[str, Sensor],
    model: Mapping[str, Mapping[str, FloatArray]] | None = None,
) -> tuple[list[Recording], list[Exclusion]]:
    """The recordings with every excluded sample of a reference channel set to NaN, and why.

    `model` maps recording name -> channel -> the model's node at its times (for the stuck and
    lag checks).
    """
    out, found = [], []
    for rec in recs:
        measured = dict(rec.measured_K)
        for ch, sensor in sensors.items():
            if not sensor.reference or ch not in measured:
                continue
            m = (model or {}).get(rec.name, {}).get(ch)
            bad, why = check_channel(rec, sensor, m)
            found += why
            if bad.any():
                measured[ch] = np.where(bad, np.nan, measured[ch])
        out.append(Recording(rec.name, rec.trace, measured, rec.signals))
    return out, found
