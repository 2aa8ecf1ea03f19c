"""Residual analysis: what the calibrated model still misses, and what it goes with.

For each fitted channel the residual r = model - measurement is resampled on a common grid;
the heat flow it implies is Q = -C r' (C the capacity the channel's node sees: the coolant
and the coolant-facing metal while the thermostat is closed), smoothed over a minute. Both
are correlated with every available signal and model state; the ranked list of suspects is
what the effect library is searched against.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from vtms_ecu.calibration.fit import Prediction
from vtms_ecu.model.effects import EFFECTS
from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.params import COOLANT, NODES, SOLIDS
from vtms_ecu.model.simulate import FLOW_CHANNELS

GRID_S = 10.0
SMOOTH_S = 60.0


@dataclass(frozen=True)
class Suspect:
    signal: str
    correlation: float  # with the residual
    heat_flow_correlation: float  # with the implied missing heat flow
    score: float  # max of both magnitudes

    def as_dict(self) -> dict[str, object]:
        return {
            "signal": self.signal,
            "correlation": round(self.correlation, 4),
            "heat_flow_correlation": round(self.heat_flow_correlation, 4),
            "score": round(self.score, 4),
        }


def acf_sum(e: FloatArray) -> float:
    """The autocorrelation of a centred residual summed from lag 0 up to its first zero.

    Twice it, less one, is the samples per independent one (the integrated correlation
    time); nil residuals give 0.
    """
    ee = float(e @ e)
    if e.size == 0 or ee <= 0.0:
        return 0.0
    acf = np.correlate(e, e, "full")[e.size - 1 :] / ee
    first_zero = int(np.argmax(acf <= 0.0)) or acf.size
    return float(np.sum(acf[:first_zero]))


def _smooth(x: FloatArray, n: int) -> FloatArray:
    if n <= 1 or len(x) < n:
        return x
    k = np.ones(n) / n
    return np.convolve(np.pad(x, (n // 2, n - 1 - n // 2), mode="edge"), k, mode="valid")


def signal_table(p: Prediction, grid: FloatArray) -> dict[str, FloatArray]:
    """Every input signal and model state of one prediction on a time grid."""
    rec, res = p.recording, p.result
    t = rec.trace.time_s
    out: dict[str, FloatArray] = {}
    for name, values in rec.signals.items():
        if name == "time_s":
            continue
        out[name] = np.interp(grid, t, values)
    running = np.interp(grid, t, rec.trace.engine_running.astype(np.float64))
    out["engine_off"] = 1.0 - running
    out["time_since_start_s"] = grid - grid[0]
    for i, node in enumerate(NODES):
        out[node] = np.interp(grid, res.time_s, res.temps_K[:, i])
    out["thermostat_opening"] = np.interp(grid, res.time_s, res.opening)
    for ch in FLOW_CHANNELS:
        out[ch] = np.interp(grid, res.time_s, res.channels[ch])
    return out


def analyse(
    preds: Sequence[Prediction], channel: str, capacity_J_per_K: Sequence[float]
) -> tuple[list[Suspect], dict[str, FloatArray]]:
    """Ranked suspects for one channel, and the pooled residual series (for plots)."""
    c = np.asarray(capacity_J_per_K)
    c_eff = float(c[[NODES.index(n) for n in (*COOLANT, *SOLIDS) if n != "radiator"]].sum())
    resid, heat, table = [], [], {}
    for p in preds:
        if channel not in p.model_K:
            continue
        t = p.recording.trace.time_s
        grid = np.arange(t[0], t[-1] + 1e-9, GRID_S)
        r = np.interp(grid, t, p.model_K[channel] - p.recording.measured_K[channel])
        ok = np.isfinite(r)
        rs = _smooth(np.where(ok, r, 0.0), int(SMOOTH_S / GRID_S))
        q = -c_eff * np.gradient(rs, grid)
        sig = signal_table(p, grid)
        resid.append(r[ok])
        heat.append(q[ok])
        for k, v in sig.items():
            table.setdefault(k, []).append(v[ok])
    if not resid:
        return [], {}
    r_all, q_all = np.concatenate(resid), np.concatenate(heat)
    suspects = []
    for name, parts in table.items():
        if len(parts) != len(resid):
            continue  # not available in every recording
        x = np.concatenate(parts)
        suspects.append(Suspect(name, _corr(x, r_all), _corr(x, q_all), 0.0))
    suspects = [
        Suspect(s.signal, s.correlation, s.heat_flow_correlation,
                max(abs(s.correlation), abs(s.heat_flow_correlation)))
        for s in suspects
    ]  # fmt: skip
    suspects.sort(key=lambda s: -s.score)
    return suspects, {"residual_K": r_all, "heat_flow_W": q_all, **{
        k: np.concatenate(v) for k, v in table.items() if len(v) == len(resid)
    }}  # fmt: skip


def _corr(x: FloatArray, y: FloatArray) -> float:
    if x.size < 3 or np.std(x) < 1e-12 or np.std(y) < 1e-12:
        return 0.0
    return float(np.corrcoef(x, y)[0, 1])


def effect_support(suspects: Sequence[Suspect]) -> dict[str, float]:
    """Per library effect: the strongest suspect score among the signals it depends on."""
    by = {s.signal: s.score for s in suspects}
    out = {}
    for name, cls in EFFECTS.items():
        keys = [_alias(d) for d in cls.depends_on]
        out[name] = max((by.get(k, 0.0) for k in keys), default=0.0)
    return out


def _alias(name: str) -> str:
    return {"fan_duty_pct": "fan_duty", "mdot_heater_kg_s": "mdot_heater_kg_s"}.get(name, name)
