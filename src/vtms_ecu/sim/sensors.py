"""One sensor model for every synthetic measurement: lag, noise, quantisation, faults.

A reading is the true temperature through a first-order element (the sensor body: tau
dy/dt = u - y, solved exactly for an input linear between samples), sampled, plus white noise,
rounded to the resolution, then the faults of the channel applied. Arrays in, arrays out; the
random numbers come from the caller's seeded ``numpy.random.Generator``, so a run is
reproducible.

Typical figures (the presets below): a production NTC coolant sensor in a brass housing reads
with tau 1-3 s at 0.1 K resolution and little noise; a 1.5 mm sheathed type-K thermocouple in a
drilled hole responds in 1-2 s (tau), with ~0.3 K rms of noise from the amplifier and the
engine's electrical environment (manufacturer sheath data; bench practice).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from .properties import ZERO_DEGC_K, FloatArray

FAULT_KINDS = ("gap", "stuck", "open_circuit", "jump")


@dataclass(frozen=True)
class SensorFault:
    """A fault between ``start_s`` and ``end_s`` (reading times).

    gap: no reading (NaN); stuck: the reading at ``start_s`` held; open_circuit: the reading
    is ``value`` (a DAQ's burn-out level, in the readings' unit); jump: ``value`` added (a
    thermocouple junction that moved or a connector that changed its contact).
    """

    kind: str
    start_s: float
    end_s: float = math.inf
    value: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"sensor fault {self.kind!r}: choose from {FAULT_KINDS}")
        if not self.end_s > self.start_s:
            raise ValueError("sensor fault: end_s must be after start_s")


@dataclass(frozen=True)
class SensorModel:
    time_constant_s: float
    noise_K: float
    quantum_K: float
    faults: tuple[SensorFault, ...] = ()
    quantum_origin_K: float = ZERO_DEGC_K  # readings are rounded on the degC grid

    def measure(
        self,
        time_s: FloatArray,
        true_K: FloatArray,
        rng: np.random.Generator,
        at_s: FloatArray | None = None,
    ) -> FloatArray:
        """Readings of ``true_K`` (given at ``time_s``) at ``at_s`` (default: ``time_s``)."""
        y = first_order_lag(time_s, true_K, self.time_constant_s)
        t_out = time_s if at_s is None else np.asarray(at_s, dtype=np.float64)
        if at_s is not None:
            y = np.interp(t_out, time_s, y)
        if self.noise_K > 0.0:
            y = y + rng.normal(0.0, self.noise_K, len(y))
        y = quantise(y, self.quantum_K, self.quantum_origin_K)
        return apply_faults(t_out, y, self.faults)


def first_order_lag(time_s: FloatArray, u: FloatArray, tau_s: float) -> FloatArray:
    """tau y' = u - y with y(t0) = u(t0), exact for u linear between samples (any steps)."""
    t = np.asarray(time_s, dtype=np.float64)
    u = np.asarray(u, dtype=np.float64)
    if tau_s <= 0.0 or len(u) < 2:
        return u.copy()
    h = np.diff(t)
    if np.any(h <= 0):
        raise ValueError("first_order_lag: time must increase")
    if np.allclose(h, h[0], rtol=1e-9, atol=0.0):
        a = math.exp(-h[0] / tau_s)
        c = tau_s * (1.0 - a) / h[0]
        b = np.array([1.0 - c, c - a])
        zi = np.array([u[0] - b[0] * u[0]])  # the filter's state for y[0] = u[0]
        y, _ = lfilter(b, [1.0, -a], u, zi=zi)
        return np.asarray(y, dtype=np.float64)
    y = np.empty_like(u)
    y[0] = u[0]
    a_k = np.exp(-h / tau_s)
    c_k = tau_s * (1.0 - a_k) / h
    for k in range(len(h)):
        y[k + 1] = a_k[k] * y[k] + (1.0 - c_k[k]) * u[k + 1] + (c_k[k] - a_k[k]) * u[k]
    return y


def quantise(y: FloatArray, quantum: float, origin: float = 0.0) -> FloatArray:
    if quantum <= 0.0:
        return np.asarray(y, dtype=np.float64)
    return np.round((np.asarray(y) - origin) / quantum) * quantum + origin


def apply_faults(time_s: FloatArray, y: FloatArray, faults: tuple[SensorFault, ...]) -> FloatArray:
    out = np.array(y, dtype=np.float64)
    for f in faults:
        sel = (time_s >= f.start_s) & (time_s < f.end_s)
        if not sel.any():
            continue
        if f.kind == "gap":
            out[sel] = np.nan
        elif f.kind == "stuck":
            out[sel] = out[np.flatnonzero(sel)[0]]
        elif f.kind == "open_circuit":
            out[sel] = f.value
        else:  # jump
            out[sel] += f.value
    return out


#: Production coolant sensor (NTC, brass housing): the ECU's CoolantTempEngineOut.
PRODUCTION_COOLANT = SensorModel(time_constant_s=2.0, noise_K=0.05, quantum_K=0.1)
#: Sheathed type-K thermocouple (1.5 mm) on a bench: valve bridge, head-jacket coolant.
THERMOCOUPLE = SensorModel(time_constant_s=1.5, noise_K=0.3, quantum_K=0.1)
#: Oil temperature sender in the sump (PT1000 in a steel sleeve).
OIL_SENDER = SensorModel(time_constant_s=4.0, noise_K=0.1, quantum_K=0.1)
