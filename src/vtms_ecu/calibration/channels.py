"""The measured channels of a calibration: the node each one sees, its sensor, and its checks.

A production coolant or oil sensor and a thermocouple in the valve bridge are different
instruments: each channel has its own white noise (estimated from the data unless stated) and
its own first-order lag (stated; the model is compared through a sensor of that time
constant). Reference channels (every channel but the production sensors: head thermocouples
on a test bed, `--channel-map`) are checked before they are fitted, by the rules `vtms-ecu
accuracy` scores with; a stretch that is missing, out of range, stuck (an open thermocouple
held at a constant), jumps (a moved junction) or a channel that lags far behind the coolant
sensor is excluded from the fit and listed in the report, never fitted silently.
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
# The rules are those `vtms-ecu accuracy` applies before it scores (accuracy/checks.py): one
# set of rules for what is not a measurement, whether it is to be scored or fitted.


@dataclass(frozen=True)
class Exclusion:
    """Samples of one channel of one recording left out of the fit, and why."""

    recording: str
    channel: str
    reason: str  # gap | out_of_range | stuck | jump | lag (accuracy.checks)
    t0_s: float  # from the recording's start
    t1_s: float
    samples: int
    detail: str

    def as_dict(self) -> dict[str, Any]:
        return {"recording": self.recording, "channel": self.channel, "reason": self.reason,
                "t0_s": round(self.t0_s, 1), "t1_s": round(self.t1_s, 1),
                "samples": self.samples, "detail": self.detail}  # fmt: skip


def check_channel(rec: Recording, channel: str) -> tuple[np.ndarray, list[Exclusion]]:
    """The samples of one reference channel to exclude (a mask) and each flag's reason."""
    from vtms_ecu.accuracy.checks import MAX_LAG_S, Context, check_reference, lag_s

    t = rec.trace.time_s - rec.trace.time_s[0]
    coolant = rec.measured_K.get("coolant_engine_out_degC")
    coolant_degC = None if coolant is None else coolant - 273.15
    ctx = Context(
        t,
        rec.trace.engine_speed_rad_s * 30.0 / math.pi,
        rec.trace.bmep_Pa / 1e5,
        rec.trace.engine_running.astype(np.float64),
        coolant_degC,
    )
    y = rec.measured_K[channel] - 273.15
    usable, flags = check_reference(channel, y, ctx)
    found = [
        Exclusion(rec.name, channel, f.reason, f.first_s, f.last_s, f.samples, f.detail)
        for f in flags
    ]
    bad = ~usable
    # A thermocouple that follows the production coolant sensor far later than its own lag
    # has come loose from what it measures: the whole channel is out.
    lag = None if coolant_degC is None else lag_s(t, np.where(bad, np.nan, y), coolant_degC)
    if lag is not None and lag > MAX_LAG_S:
        late = f"follows the coolant sensor {lag:.0f} s late"
        found.append(
            Exclusion(rec.name, channel, "lag", float(t[0]), float(t[-1]), int((~bad).sum()), late)
        )
        bad[:] = True
    return bad, found


def screen_reference(
    recs: Sequence[Recording], sensors: Mapping[str, Sensor]
) -> tuple[list[Recording], list[Exclusion]]:
    """The recordings with every excluded sample of a reference channel set to NaN, and why."""
    out, found = [], []
    for rec in recs:
        measured = dict(rec.measured_K)
        for ch, sensor in sensors.items():
            if not sensor.reference or ch not in measured:
                continue
            bad, why = check_channel(rec, ch)
            found += why
            if bad.any():
                measured[ch] = np.where(bad, np.nan, measured[ch])
        out.append(Recording(rec.name, rec.trace, measured, rec.signals))
    return out, found
