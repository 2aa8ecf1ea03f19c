"""Bounded nonlinear least squares of the model against recordings, in the thesis's order.

The model is the product's own (`Model.step` through `simulate`), so what is fitted is what
the daemon runs. Residuals are model minus measurement on a coarse grid (`spacing_s`): the
measured channels are slow, and a coarse grid keeps the Jacobian cheap without losing
information. Stages (thesis ch. 3.3): the warm-up before the thermostat opens fits the heat
distribution, the hot part the heat rejection to ambient, then the thermostat; a last joint
pass over all parameters gives the uncertainties and correlations from its Jacobian.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration.data import CHANNELS, Recording
from vtms_ecu.calibration.parallel import run_many
from vtms_ecu.model.effects import Effect, with_effects
from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.network import Model, State
from vtms_ecu.model.params import ThermalParams
from vtms_ecu.model.simulate import Result, simulate

log = logging.getLogger(__name__)

WARMUP_MARGIN_K = 4.0
PRIOR_NOISE_K = 0.05  # sensor noise of a good coolant sensor, scale of the prior residuals
PRIOR_LOG_SIGMA = math.log(2.0)  # a multiplier's prior spread: a factor of two
PRIOR_SHIFT_SIGMA = {"mass_shift": 0.2, "thermostat_offset_K": 5.0}


def _prior(x: FloatArray, names: Sequence[str]) -> FloatArray:
    out = np.empty(len(names))
    for i, n in enumerate(names):
        if n in PRIOR_SHIFT_SIGMA:
            out[i] = x[i] / PRIOR_SHIFT_SIGMA[n]
        else:
            out[i] = math.log(max(x[i], 1e-9)) / PRIOR_LOG_SIGMA
    return out  # warm-up ends this far below the thermostat's first opening point


@dataclass(frozen=True)
class Setup:
    """What every simulation of a calibration shares."""

    base: ThermalParams  # the vehicle file's parameters, without effects
    solid_cp: tuple[float, ...] | None = None
    dt_s: float = 2.0
    spacing_s: float = 10.0
    channels: tuple[str, ...] = ("coolant_engine_out_degC",)
    progress: Callable[[str], None] | None = None

    def for_workers(self) -> Setup:
        """The setup as worker processes get it: a progress callback does not travel."""
        return dataclasses.replace(self, progress=None)

    @property
    def opening_start_K(self) -> float:
        th = self.base.thermostat
        closed = [t for t, o in zip(th.heating_temps_K, th.heating_opening, strict=True) if o <= 0]
        return closed[-1] if closed else th.heating_temps_K[0]


@dataclass(frozen=True)
class Candidate:
    """A model variant: the calibration values plus effect classes with their values."""

    values: dict[str, float]
    effects: tuple[Effect, ...] = ()

    def params(self, setup: Setup) -> ThermalParams:
        applied = cp.apply(setup.base, self.values, setup.solid_cp)
        return with_effects(applied, self.effects)


@dataclass(frozen=True)
class Prediction:
    recording: Recording
    result: Result
    model_K: dict[str, FloatArray]  # channel -> model at the recording's times (as measured)


def predict(
    setup: Setup, cand: Candidate, rec: Recording, model: Model | None = None
) -> Prediction:
    """Run the model over a recording from a soaked start at the first coolant reading."""
    model = model or Model(cand.params(setup))
    state = State.uniform(rec.initial_K)
    result = simulate(model, rec.trace, setup.dt_s, state)
    t = rec.trace.time_s
    out: dict[str, FloatArray] = {}
    for ch, node in CHANNELS.items():
        if ch not in rec.measured_K:
            continue
        temp = np.interp(t, result.time_s, result.node(node))
        for e in cand.effects:
            if e.filters_measurement and e.acts_on == node:
                temp = e.measure(t, temp, e.values)
        out[ch] = temp
    return Prediction(rec, result, out)


def predict_all(setup: Setup, cand: Candidate, recs: Sequence[Recording]) -> list[Prediction]:
    model = Model(cand.params(setup))
    return [predict(setup, cand, r, model) for r in recs]


def metrics(preds: Sequence[Prediction], channels: Sequence[str]) -> dict[str, dict[str, float]]:
    """rmse_K, mae_K, max_abs_K and samples per channel over all valid measured samples."""
    out: dict[str, dict[str, float]] = {}
    for ch in channels:
        errs = [(p.model_K[ch] - p.recording.measured_K[ch]) for p in preds if ch in p.model_K]
        e = np.concatenate(errs) if errs else np.empty(0)
        e = e[np.isfinite(e)]
        if e.size == 0:
            continue
        out[ch] = {
            "rmse_K": float(np.sqrt(np.mean(e * e))),
            "mae_K": float(np.mean(np.abs(e))),
            "max_abs_K": float(np.max(np.abs(e))),
            "samples": int(e.size),
        }
    return out


def time_to_K(time_s: FloatArray, temp_K: FloatArray, level_K: float) -> float | None:
    """Time from the start until a channel first reaches a level (None: never)."""
    hit = np.flatnonzero(np.asarray(temp_K) >= level_K)
    return float(time_s[hit[0]] - time_s[0]) if hit.size else None


WARM_LEVEL_K = 273.15 + 80.0  # the warm-up's end that engineers time: 80 degC


def warm_up_times(
    preds: Sequence[Prediction], channel: str = "coolant_engine_out_degC"
) -> list[dict[str, Any]]:
    """Time to reach 80 degC on a channel, measured and model, per recording.

    Recordings (or pieces after a logging gap) that start at or above 80 degC have no warm-up
    to time and are left out, and so are those without the channel.
    """
    out = []
    for p in preds:
        if channel not in p.model_K or p.recording.initial_K >= WARM_LEVEL_K:
            continue
        t = p.recording.trace.time_s
        measured = np.nan_to_num(p.recording.measured_K[channel], nan=0.0)
        meas = time_to_K(t, measured, WARM_LEVEL_K)
        model = time_to_K(t, p.model_K[channel], WARM_LEVEL_K)
        out.append({
            "recording": p.recording.name,
            "measured_s": meas,
            "model_s": model,
            "error_s": None if meas is None or model is None else model - meas,
        })  # fmt: skip
    return out


# --- the stages ------------------------------------------------------------------------------


@dataclass
class FitResult:
    values: dict[str, float]
    fitted: tuple[str, ...]
    cost: float
    rmse_K: float
    uncertainty: dict[str, float] = field(default_factory=dict)
    correlation: dict[str, dict[str, float]] = field(default_factory=dict)
    evaluations: int = 0
    jac: FloatArray | None = None  # d residual / d fitted, data rows only
    fun: FloatArray | None = None  # residual at the solution, data rows only


def _grid_masks(
    setup: Setup, recs: Sequence[Recording], stage: str
) -> list[tuple[Recording, FloatArray, dict[str, np.ndarray]]]:
    """Per recording: the part to simulate, the fit grid and the samples of the stage."""
    out = []
    limit = setup.opening_start_K - WARMUP_MARGIN_K
    for rec in recs:
        t = rec.trace.time_s
        coolant = rec.measured_K.get("coolant_engine_out_degC")
        grid = np.arange(t[0], t[-1] + 1e-9, setup.spacing_s)
        warm_end = t[-1]
        if coolant is not None:
            hot = np.flatnonzero(np.nan_to_num(coolant, nan=-1.0) >= limit)
            warm_end = t[hot[0]] if hot.size else t[-1]
        if stage == "warmup":
            if warm_end - t[0] < 120.0:  # a warm restart: no warm-up to learn from
                continue
            sel_t = grid <= warm_end
            use = rec.window(0.0, float(warm_end - t[0]) + setup.spacing_s, rec.name)
        else:
            sel_t = grid > warm_end if stage == "hot" else np.ones(grid.shape, dtype=bool)
            use = rec
            if not sel_t.any():
                continue
        masks = {}
        for ch in setup.channels:
            m = rec.measured_K.get(ch)
            if m is None:
                continue
            val = np.interp(grid, t, np.nan_to_num(m, nan=np.nan))
            masks[ch] = sel_t & np.isfinite(val)
        out.append((use, grid, masks))
    return out


Plan = list[tuple[Recording, FloatArray, dict[str, np.ndarray], dict[str, FloatArray]]]


def make_plan(setup: Setup, recs: Sequence[Recording], stage: str) -> Plan:
    """What a stage compares: per recording the part to run, its grid, masks and data."""
    plan = []
    for use, grid, masks in _grid_masks(setup, recs, stage):
        meas = {ch: np.interp(grid, use.trace.time_s, use.measured_K[ch]) for ch in masks}
        plan.append((use, grid, masks, meas))
    return plan


def plan_residuals(setup: Setup, plan: Plan, cand: Candidate) -> FloatArray:
    """Model minus measurement on the plan's grid, channels and recordings in order."""
    model = Model(cand.params(setup))
    res = []
    for use, grid, masks, meas in plan:
        pred = predict(setup, cand, use, model)
        for ch, mask in masks.items():
            g = np.interp(grid, use.trace.time_s, pred.model_K[ch])
            res.append((g - meas[ch])[mask])
    return np.concatenate(res) if res else np.zeros(0)


@dataclass(frozen=True)
class Residuals:
    """Residuals on a stage's grid as a function of the fitted vector (picklable: the
    Jacobian's columns run in worker processes, `calibration.parallel`)."""

    setup: Setup
    plan: Plan
    names: tuple[str, ...]
    n_core: int
    fixed: Mapping[str, float]
    fixed_effects: tuple[Effect, ...]
    fitted_effects: tuple[tuple[type[Effect], int, int], ...]
    prior_weight: float

    def __call__(self, x: FloatArray) -> FloatArray:
        n_core = self.n_core
        values = dict(self.fixed)
        values.update(zip(self.names[:n_core], x[:n_core].tolist(), strict=True))
        effects = list(self.fixed_effects)
        for et, i, k in self.fitted_effects:
            effects.append(et(tuple(float(v) for v in x[i : i + k])))
        out = plan_residuals(self.setup, self.plan, Candidate(values, tuple(effects)))
        prior = self.prior_weight * _prior(x[:n_core], self.names[:n_core])
        return np.concatenate([out, prior])


def _call(fn: Residuals, x: FloatArray) -> FloatArray:
    return fn(x)


def _residual_fn(
    setup: Setup,
    recs: Sequence[Recording],
    stage: str,
    names: Sequence[str],
    fixed: Mapping[str, float],
    fixed_effects: Sequence[Effect],
    fitted_effects: Sequence[tuple[type[Effect], int, int]],
) -> tuple[Residuals, int]:
    """Residuals on the stage's grid as a function of the fitted vector; also its size."""
    plan = make_plan(setup, recs, stage)
    n_res = int(sum(int(m.sum()) for *_, masks, _ in plan for m in masks.values()))
    n_core = len(names) - sum(k for _, _, k in fitted_effects)
    # A weak prior keeps the vehicle file's values unless the data say otherwise (the thesis
    # changes the most reliable data last): a factor of two away from the file costs as much
    # as the measurement noise over the whole fit.
    prior_weight = PRIOR_NOISE_K * math.sqrt(max(n_res, 1))
    fn = Residuals(
        setup.for_workers(),
        plan,
        tuple(names),
        n_core,
        dict(fixed),
        tuple(fixed_effects),
        tuple(fitted_effects),
        prior_weight,
    )
    return fn, n_res


def fit(
    setup: Setup,
    recs: Sequence[Recording],
    stage: str,
    names: Sequence[str],
    start: Mapping[str, float],
    effects: Sequence[Effect] = (),
    fit_effects: bool = False,
    starts: int = 1,
    max_nfev: int = 40,
    seed: int = 0,
) -> FitResult:
    """Fit `names` (and the effects' parameters if `fit_effects`) with the rest at `start`."""
    names = list(names)
    lo = [cp.BY_NAME[n].lo for n in names]
    hi = [cp.BY_NAME[n].hi for n in names]
    x0 = [float(start[n]) for n in names]
    scale = [max(1.0, abs(cp.BY_NAME[n].hi - cp.BY_NAME[n].lo) / 10.0) for n in names]
    fitted: list[tuple[type[Effect], int, int]] = []
    fixed_effects = list(effects)
    if fit_effects:
        for e in effects:
            fitted.append((type(e), len(names), len(e.parameters)))
            for p, v in zip(e.parameters, e.values, strict=True):
                names.append(f"{e.name}.{p.name}")
                lo.append(p.lo)
                hi.append(p.hi)
                x0.append(v)
                scale.append(p.scale)
        fixed_effects = []
    if not names:
        return FitResult(dict(start), (), 0.0, math.nan)
    fixed = {k: v for k, v in start.items() if k not in names}
    fn, n_res = _residual_fn(setup, recs, stage, names, fixed, fixed_effects, fitted)
    counter = [0]
    if n_res < len(names) + 2:
        log.info("stage %s: %d residual samples, not enough to fit; skipped", stage, n_res)
        return FitResult(dict(start), (), 0.0, math.nan)
    lo_a, hi_a = np.array(lo), np.array(hi)
    rng = np.random.default_rng(seed)
    trials = [np.clip(np.array(x0), lo_a, hi_a)]
    for _ in range(starts - 1):
        # Multi-start: log-uniform around the start for multipliers, uniform for shifts.
        u = rng.uniform(-1.0, 1.0, len(names))
        x = np.array(x0) * np.exp(0.6 * u)
        shift = lo_a < 0
        x[shift] = np.array(x0)[shift] + 0.3 * u[shift] * (hi_a - lo_a)[shift]
        trials.append(np.clip(x, lo_a + 1e-9, hi_a - 1e-9))
    # Finite-difference steps sized to what moves the model: a few percent of a multiplier,
    # a few tenths of a kelvin of an offset. Steps much smaller than the model's own
    # discreteness (thermostat, fan switch, time step) would see no slope at all.
    steps = np.array([
        0.3 if n == "thermostat_offset_K" else 0.02 if n == "mass_shift" else
        (0.03 * sc if "." in n else 0.0) for n, sc in zip(names, scale, strict=True)
    ])  # fmt: skip
    cache: dict[bytes, FloatArray] = {}

    def fun(x: FloatArray) -> FloatArray:
        key = x.tobytes()
        if key not in cache:
            cache.clear()
            counter[0] += 1
            cache[key] = fn(x)
        return cache[key]

    def jac(x: FloatArray) -> FloatArray:
        f0 = fun(x)
        hs, points = [], []
        for i in range(len(x)):
            h = steps[i] if steps[i] > 0 else 0.03 * max(abs(x[i]), 0.1)
            if x[i] + h > hi_a[i]:
                h = -h  # step inwards at the upper bound
            xh = x.copy()
            xh[i] += h
            hs.append(h)
            points.append(xh)
        counter[0] += len(points)
        runs = run_many(_call, fn, points)
        return np.column_stack([(r - f0) / h for r, h in zip(runs, hs, strict=True)])

    best = None
    for x_init in trials:
        sol = least_squares(
            fun,
            x_init,
            jac=jac,
            bounds=(lo_a, hi_a),
            x_scale=np.array(scale),
            max_nfev=max_nfev,
            xtol=1e-4,
            ftol=1e-5,
        )
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    values = dict(start)
    values.update(zip(names, best.x.tolist(), strict=True))
    rmse = float(np.sqrt(np.mean(best.fun[:n_res] ** 2)))
    unc, corr = _uncertainty(best.jac, best.fun, names)
    if setup.progress:
        setup.progress(f"{stage}: rmse {rmse:.3f} K after {counter[0]} runs")
    return FitResult(
        values,
        tuple(names),
        float(best.cost),
        rmse,
        unc,
        corr,
        counter[0],
        np.asarray(best.jac)[:n_res],
        np.asarray(best.fun)[:n_res],
    )


def _uncertainty(
    jac: FloatArray, fun: FloatArray, names: Sequence[str]
) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
    """1-sigma from the Gauss-Newton covariance s^2 (J^T J)^-1; residuals taken as white.

    Residuals of slow temperatures are correlated in time, so these are lower bounds; the
    correlations show which parameters the data cannot tell apart.
    """
    m, n = jac.shape
    if m <= n:
        return {}, {}
    s2 = float(fun @ fun) / (m - n)
    jtj = jac.T @ jac
    cov = np.linalg.pinv(jtj) * s2
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sig, sig)
    unc = {k: float(s) for k, s in zip(names, sig, strict=True)}
    cor = {
        a: {b: (float(corr[i, j]) if np.isfinite(corr[i, j]) else 0.0) for j, b in enumerate(names)}
        for i, a in enumerate(names)
    }
    return unc, cor


def stage_names(stage: str) -> tuple[str, ...]:
    return tuple(p.name for p in cp.PARAMETERS if p.stage == stage)


def calibrate_staged(
    setup: Setup,
    recs: Sequence[Recording],
    start: Mapping[str, float] | None = None,
    effects: Sequence[Effect] = (),
    starts: int = 3,
    max_nfev: int = 30,
) -> tuple[dict[str, float], list[FitResult]]:
    """Warm-up, hot, thermostat, then all parameters jointly (with the effects' parameters)."""
    values = dict(start or cp.defaults())
    stages = []
    eff = tuple(effects)
    for stage, n_starts in (("warmup", starts), ("hot", 1), ("thermostat", 1)):
        r = fit(setup, recs, stage, stage_names(stage), values, eff, False, n_starts, max_nfev)
        values = {k: v for k, v in r.values.items() if k in cp.BY_NAME}
        stages.append(r)
    final = joint_fit(setup, recs, values, eff, max_nfev)
    stages.append(final)
    return final.values, stages


# A joint pass is restarted from where the last one stopped while it lowers the calibration
# RMSE by at least RESTART_GAIN (relative), at most JOINT_PASSES passes in all. The hot
# phase's cost is rough (the thermostat's hysteresis): the trust region shrinks on its
# ripples and the pass stops on the tolerance far from the basin's floor; a fresh pass
# starts with a full-size region. On the reference plant's EGR data a second pass from the
# staged baseline lowered the calibration RMSE from 0.745 to 0.495 K.
JOINT_PASSES = 4
RESTART_GAIN = 0.02


def joint_fit(
    setup: Setup,
    recs: Sequence[Recording],
    values: Mapping[str, float],
    effects: Sequence[Effect] = (),
    max_nfev: int = 30,
) -> FitResult:
    """All base parameters and the effects' parameters together, restarted while it pays."""
    names = [p.name for p in cp.PARAMETERS]
    best = fit(setup, recs, "all", names, values, effects, True, 1, max_nfev)
    for _ in range(JOINT_PASSES - 1):
        r = fit(setup, recs, "all", names, *split_values(best.values, effects), True, 1, max_nfev)
        paid = r.rmse_K < best.rmse_K * (1.0 - RESTART_GAIN)
        if r.rmse_K < best.rmse_K:
            best = r
        if not paid:
            break
    return best


def split_values(
    values: Mapping[str, float], effects: Sequence[Effect]
) -> tuple[dict[str, float], tuple[Effect, ...]]:
    """Core values and the effects rebuilt from 'effect.param' keys of a fit."""
    core = {k: v for k, v in values.items() if k in cp.BY_NAME}
    out = []
    for e in effects:
        vals = tuple(
            float(values.get(f"{e.name}.{p.name}", v))
            for p, v in zip(e.parameters, e.values, strict=True)
        )
        out.append(type(e)(vals))
    return core, tuple(out)
