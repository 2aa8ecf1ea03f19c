"""Bounded nonlinear least squares of the model against recordings, in the thesis's order.

The model is the product's own (`Model.step` through `simulate`), so what is fitted is what
the daemon runs. Residuals are model minus measurement on a coarse grid (`spacing_s`): the
measured channels are slow, and a coarse grid keeps the Jacobian cheap without losing
information. Stages (thesis ch. 3.3): the warm-up before the thermostat opens fits the heat
distribution, the hot part the heat rejection to ambient, then the thermostat; a last joint
pass over all parameters gives the uncertainties and correlations from its Jacobian. With
reference channels (head thermocouples) a fourth stage fits the metal's lead over the coolant.

Each channel's rows are weighted by 1 / (sigma sqrt(n_c)): sigma the residual the channel is
left with (predicted from the start's Jacobian, at least the sensor's noise) and n_c the
samples per independent one (the residual's correlation, at least a minute's), so that a
channel counts its independent samples at its own accuracy. Every fitted parameter adds the
row (theta - theta0) / sigma_prior of the vehicle file's `[uncertainty]` (log theta for a
multiplier): a Gaussian prior, and the posterior is the Gauss-Newton covariance of both.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares, lsq_linear

from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration.channels import PRODUCTION, Sensor, sensor_response
from vtms_ecu.calibration.data import CHANNELS, Recording
from vtms_ecu.calibration.parallel import run_many
from vtms_ecu.calibration.residuals import acf_sum
from vtms_ecu.model.effects import Effect, with_effects
from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.network import Model, State
from vtms_ecu.model.params import ThermalParams
from vtms_ecu.model.simulate import Result, simulate
from vtms_ecu.model.uncertainty import Uncertainty

log = logging.getLogger(__name__)

WARMUP_MARGIN_K = 4.0  # warm-up ends this far below the thermostat's first opening point
NOISE_K = 0.05  # noise of a channel without a sensor record: a good coolant sensor's
# A channel's residual counts one independent sample per this time at least [s]: a slow
# temperature's successive samples are not independent (the effect loop's floor, too).
MIN_CORRELATION_S = 60.0
# A fit is repeated from its solution with the weights measured there while they differ from
# those it ran with by more than this factor, at most REWEIGHT_PASSES times.
REWEIGHT = 1.5
REWEIGHT_PASSES = 2


def is_shift(name: str) -> bool:
    """A shift (0: as the file says, prior in its unit) rather than a multiplier (1)."""
    return cp.BY_NAME[name].start == 0.0


@dataclass(frozen=True)
class Prior:
    """The Gaussian prior rows of the fitted parameters: whiten @ (u(theta) - u0) / sigma.

    u is log(theta) for a multiplier and theta for a shift; u0 is 0 (the file's values)
    unless the setup moves a centre (a logged fuel flow); `whiten` is the inverse Cholesky
    factor of their prior correlation.
    """

    sigma: FloatArray
    shift: tuple[bool, ...]
    whiten: FloatArray
    center: FloatArray

    @classmethod
    def of(
        cls, uncertainty: Uncertainty, names: Sequence[str], center: Mapping[str, float]
    ) -> Prior:
        index = [uncertainty.names.index(n) for n in names]
        corr = np.asarray(uncertainty.correlation, dtype=np.float64)[np.ix_(index, index)]
        chol = np.linalg.cholesky(corr + 1e-12 * np.eye(len(names)))
        return cls(
            np.array([uncertainty.std(n) for n in names], dtype=np.float64),
            tuple(is_shift(n) for n in names),
            np.linalg.inv(chol),
            np.array([center.get(n, 0.0) for n in names], dtype=np.float64),
        )

    def rows(self, x: FloatArray) -> FloatArray:
        u = np.array(
            [
                v if sh else math.log(max(v, 1e-9))
                for v, sh in zip(x.tolist(), self.shift, strict=True)
            ]
        )
        out: FloatArray = self.whiten @ ((u - self.center) / self.sigma)
        return out


@dataclass(frozen=True)
class Setup:
    """What every simulation of a calibration shares."""

    base: ThermalParams  # the vehicle file's parameters, without effects
    solid_cp: tuple[float, ...] | None = None
    dt_s: float = 2.0
    spacing_s: float = 10.0
    channels: tuple[str, ...] = ("coolant_engine_out_degC",)
    progress: Callable[[str], None] | None = None
    sensors: Mapping[str, Sensor] = field(default_factory=dict)  # by channel; else CHANNELS
    uncertainty: Uncertainty = field(default_factory=Uncertainty.default)  # the priors
    prior_center: Mapping[str, float] = field(default_factory=dict)  # u0 by name; else 0

    def node(self, channel: str) -> str | None:
        """The model node a measured channel sees (None: not a channel of the model)."""
        sensor = self.sensors.get(channel)
        return sensor.node if sensor is not None else CHANNELS.get(channel)

    @property
    def reference_channels(self) -> tuple[str, ...]:
        """The fitted channels beyond the production sensors: the reference stage's data."""
        return tuple(c for c in self.channels if c not in PRODUCTION)

    def stages(self) -> tuple[str, ...]:
        """The stages this setup runs: the reference stage only with reference channels."""
        return tuple(s for s in cp.STAGES if s != "reference" or self.reference_channels)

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
    for ch in rec.measured_K:
        node = setup.node(ch)
        if node is None:
            continue
        sensor = setup.sensors.get(ch)
        seen = result.node(node)
        if sensor is not None and sensor.tau_s > 0.0:
            seen = sensor_response(result.time_s, seen, sensor.tau_s)
        temp = np.interp(t, result.time_s, seen)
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
    jac: FloatArray | None = None  # d residual / d fitted, data rows only, unweighted [K]
    fun: FloatArray | None = None  # residual at the solution, data rows only, unweighted [K]
    # The Bayesian posterior of the base parameters (data and prior, `[uncertainty]` units).
    posterior: dict[str, float] = field(default_factory=dict)
    posterior_correlation: dict[str, dict[str, float]] = field(default_factory=dict)
    weights: dict[str, dict[str, float]] = field(default_factory=dict)  # per channel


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
        for ch in setup.channels if stage != "reference" else setup.reference_channels:
            m = rec.measured_K.get(ch)
            if m is None:
                continue
            if stage == "reference" and LEAD_OVER in rec.measured_K:
                # The reference stage fits the metal's lead over the measured coolant: the
                # coolant's own path (the thermostat's band, the fan) is the other stages'.
                m = m - rec.measured_K[LEAD_OVER]
                ch = lead_key(ch)
            val = np.interp(grid, t, np.nan_to_num(m, nan=np.nan))
            masks[ch] = sel_t & np.isfinite(val)
        out.append((use, grid, masks))
    return out


LEAD_OVER = "coolant_engine_out_degC"  # what the reference stage's leads are taken over


def lead_key(channel: str) -> str:
    """The plan's key of a channel's lead over LEAD_OVER."""
    return f"{channel} - {LEAD_OVER}"


def plan_channels(key: str) -> tuple[str, str | None]:
    """A plan key's channel and the channel its lead is over (None: absolute)."""
    a, sep, b = key.partition(" - ")
    return (a, b) if sep else (a, None)


Plan = list[tuple[Recording, FloatArray, dict[str, np.ndarray], dict[str, FloatArray]]]


def make_plan(setup: Setup, recs: Sequence[Recording], stage: str) -> Plan:
    """What a stage compares: per recording the part to run, its grid, masks and data."""
    plan = []
    for use, grid, masks in _grid_masks(setup, recs, stage):
        meas = {}
        for key in masks:
            a, b = plan_channels(key)
            m = use.measured_K[a] if b is None else use.measured_K[a] - use.measured_K[b]
            meas[key] = np.interp(grid, use.trace.time_s, m)
        plan.append((use, grid, masks, meas))
    return plan


def plan_residuals(setup: Setup, plan: Plan, cand: Candidate) -> FloatArray:
    """Model minus measurement on the plan's grid, channels and recordings in order."""
    model = Model(cand.params(setup))
    res = []
    for use, grid, masks, meas in plan:
        pred = predict(setup, cand, use, model)
        for key, mask in masks.items():
            a, b = plan_channels(key)
            m = pred.model_K[a] if b is None else pred.model_K[a] - pred.model_K[b]
            g = np.interp(grid, use.trace.time_s, m)
            res.append((g - meas[key])[mask])
    return np.concatenate(res) if res else np.zeros(0)


def plan_segments(plan: Plan) -> list[tuple[str, int]]:
    """(channel, rows) of each block of `plan_residuals`'s rows, in their order."""
    return [(ch, int(mask.sum())) for _, _, masks, _ in plan for ch, mask in masks.items()]


@dataclass(frozen=True)
class ChannelWeight:
    """How a channel's rows count in a fit: its residual's scale and correlation."""

    sigma_K: float  # the residual the fit expects to leave, at least the sensor's noise
    noise_K: float
    correlation_samples: float  # grid samples per independent one
    samples: int

    @property
    def weight(self) -> float:
        return 1.0 / (self.sigma_K * math.sqrt(self.correlation_samples))

    def as_dict(self, spacing_s: float) -> dict[str, float]:
        return {
            "sigma_K": round(self.sigma_K, 4),
            "noise_K": round(self.noise_K, 4),
            "correlation_s": round(self.correlation_samples * spacing_s, 1),
            "samples": self.samples,
            "independent_samples": round(self.samples / self.correlation_samples, 1),
        }


def channel_weights(setup: Setup, plan: Plan, residual: FloatArray) -> dict[str, ChannelWeight]:
    """Each channel's scale (RMS of `residual`, at least its noise) and correlation samples."""
    segments = plan_segments(plan)
    floor = MIN_CORRELATION_S / setup.spacing_s
    by_ch: dict[str, list[FloatArray]] = {}
    i = 0
    for ch, n in segments:
        by_ch.setdefault(ch, []).append(residual[i : i + n])
        i += n
    out = {}
    for ch, parts in by_ch.items():
        noise = math.hypot(*(_noise(setup, c) for c in plan_channels(ch) if c is not None))
        e = np.concatenate(parts) if parts else np.zeros(0)
        rms = float(np.sqrt(np.mean(e * e))) if e.size else noise
        corr, total = 0.0, 0
        for part in parts:
            if part.size < 3:
                continue
            c = min(max(2.0 * acf_sum(part - np.mean(part)) - 1.0, floor), float(part.size))
            corr += c * part.size
            total += part.size
        out[ch] = ChannelWeight(
            max(rms, noise), noise, max(corr / total if total else floor, 1.0), int(e.size)
        )
    return out


def _noise(setup: Setup, channel: str) -> float:
    sensor = setup.sensors.get(channel)
    return sensor.noise_K if sensor is not None else NOISE_K


def row_weights(plan: Plan, weights: Mapping[str, ChannelWeight]) -> FloatArray:
    """The weight of every row of `plan_residuals`."""
    segs = plan_segments(plan)
    if not segs:
        return np.zeros(0)
    return np.concatenate([np.full(n, weights[ch].weight) for ch, n in segs])


@dataclass(frozen=True)
class Residuals:
    """Weighted residuals and prior rows on a stage's grid as a function of the fitted vector
    (picklable: the Jacobian's columns run in worker processes, `calibration.parallel`)."""

    setup: Setup
    plan: Plan
    names: tuple[str, ...]
    n_core: int
    fixed: Mapping[str, float]
    fixed_effects: tuple[Effect, ...]
    fitted_effects: tuple[tuple[type[Effect], int, int], ...]
    prior: Prior
    weights: FloatArray  # per data row

    def data(self, x: FloatArray) -> FloatArray:
        """Model minus measurement [K], unweighted."""
        n_core = self.n_core
        values = dict(self.fixed)
        values.update(zip(self.names[:n_core], x[:n_core].tolist(), strict=True))
        effects = list(self.fixed_effects)
        for et, i, k in self.fitted_effects:
            effects.append(et(tuple(float(v) for v in x[i : i + k])))
        return plan_residuals(self.setup, self.plan, Candidate(values, tuple(effects)))

    def prior_rows(self, x: FloatArray) -> FloatArray:
        return self.prior.rows(x[: self.n_core])

    def __call__(self, x: FloatArray) -> FloatArray:
        return np.concatenate([self.data(x) * self.weights, self.prior_rows(x)])


def _call(fn: Residuals, x: FloatArray) -> FloatArray:
    return fn.data(x)


def _residual_fn(
    setup: Setup,
    recs: Sequence[Recording],
    stage: str,
    names: Sequence[str],
    fixed: Mapping[str, float],
    fixed_effects: Sequence[Effect],
    fitted_effects: Sequence[tuple[type[Effect], int, int]],
) -> tuple[Residuals, int]:
    """Residuals on the stage's grid as a function of the fitted vector; also its size.

    The weights are one until `fit` has measured the channels (`channel_weights`).
    """
    plan = make_plan(setup, recs, stage)
    n_res = sum(n for _, n in plan_segments(plan))
    n_core = len(names) - sum(k for _, _, k in fitted_effects)
    fn = Residuals(
        setup.for_workers(),
        plan,
        tuple(names),
        n_core,
        dict(fixed),
        tuple(fixed_effects),
        tuple(fitted_effects),
        Prior.of(setup.uncertainty, names[:n_core], setup.prior_center),
        np.ones(n_res),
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
        0.3 if n == "thermostat_offset_K" else 0.02 if n == "mass_shift" or
        (n in cp.BY_NAME and is_shift(n)) else
        (0.03 * sc if "." in n else 0.0) for n, sc in zip(names, scale, strict=True)
    ])  # fmt: skip

    def data_jac(x: FloatArray, f0: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Unweighted data columns by finite differences in the workers; and the steps."""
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
        cols = np.column_stack([(r - f0) / h for r, h in zip(runs, hs, strict=True)])
        return cols, np.array(hs)

    def prior_jac(x: FloatArray, hs: FloatArray) -> FloatArray:
        p0 = fn.prior_rows(x)
        cols = []
        for i, h in enumerate(hs):
            xh = x.copy()
            xh[i] += h
            cols.append((fn.prior_rows(xh) - p0) / h)
        return np.column_stack(cols)

    # The channels' weights from the start: what the data leave over once the linearised fit
    # (bounded, the start's Jacobian) has taken what the parameters can explain.
    x_start = trials[0]
    raw0 = fn.data(x_start)
    counter[0] += 1
    jac0, hs0 = data_jac(x_start, raw0)
    step = lsq_linear(jac0, -raw0, bounds=(lo_a - x_start, hi_a - x_start)).x
    weights = channel_weights(setup, fn.plan, raw0 + jac0 @ step)
    fn = dataclasses.replace(fn, weights=row_weights(fn.plan, weights))
    w = fn.weights
    cache: dict[bytes, FloatArray] = {
        x_start.tobytes(): np.concatenate([raw0 * w, fn.prior_rows(x_start)])
    }
    jac_cache = {x_start.tobytes(): np.vstack([jac0 * w[:, None], prior_jac(x_start, hs0)])}

    def fun(x: FloatArray) -> FloatArray:
        key = x.tobytes()
        if key not in cache:
            cache.clear()
            counter[0] += 1
            cache[key] = fn(x)
        return cache[key]

    def jac(x: FloatArray) -> FloatArray:
        key = x.tobytes()
        if key in jac_cache:
            return jac_cache.pop(key)
        f0 = fun(x)[:n_res] / w
        cols, hs = data_jac(x, f0)
        return np.vstack([cols * w[:, None], prior_jac(x, hs)])

    def solve(x_init: FloatArray, nfev: int) -> Any:
        return least_squares(
            fun,
            x_init,
            jac=jac,
            bounds=(lo_a, hi_a),
            x_scale=np.array(scale),
            max_nfev=nfev,
            xtol=1e-4,
            ftol=1e-5,
        )

    best = None
    for x_init in trials:
        sol = solve(x_init, max_nfev)
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    raw = np.asarray(best.fun)[:n_res] / w
    final_w = channel_weights(setup, fn.plan, raw)
    # Reweighted while a channel's weight at the solution differs from the one fitted with by
    # more than REWEIGHT: where the start's linearisation misjudged what the data leave, the
    # prior would otherwise pull too hard (data better than expected) or too little.
    for _ in range(REWEIGHT_PASSES):
        ratio = [final_w[ch].weight / weights[ch].weight for ch in weights]
        if all(1.0 / REWEIGHT <= r <= REWEIGHT for r in ratio):
            break
        weights = final_w
        fn = dataclasses.replace(fn, weights=row_weights(fn.plan, weights))
        w = fn.weights
        cache.clear()
        jac_cache.clear()
        best = solve(best.x, max_nfev)
        raw = np.asarray(best.fun)[:n_res] / w
        final_w = channel_weights(setup, fn.plan, raw)
    values = dict(start)
    values.update(zip(names, best.x.tolist(), strict=True))
    raw_jac = np.asarray(best.jac)[:n_res] / w[:, None]
    rmse = float(np.sqrt(np.mean(raw**2)))
    unc, corr = _uncertainty(best.jac, best.fun, names)
    # The posterior: the data weighted by what they left at the solution, and the prior.
    wj = raw_jac * row_weights(fn.plan, final_w)[:, None]
    pj = np.asarray(best.jac)[n_res:]
    post, post_corr = _posterior(wj.T @ wj + pj.T @ pj, best.x, names, fn.n_core)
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
        raw_jac,
        raw,
        post,
        post_corr,
        {ch: cw.as_dict(setup.spacing_s) for ch, cw in final_w.items()},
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
    return _std_corr(cov, names)


def _std_corr(
    cov: FloatArray, names: Sequence[str]
) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sig, sig)
    unc = {k: float(s) for k, s in zip(names, sig, strict=True)}
    cor = {
        a: {b: (float(corr[i, j]) if np.isfinite(corr[i, j]) else 0.0) for j, b in enumerate(names)}
        for i, a in enumerate(names)
    }
    return unc, cor


def _posterior(
    information: FloatArray, x: FloatArray, names: Sequence[str], n_core: int
) -> tuple[dict[str, float], dict[str, dict[str, float]]]:
    """The posterior 1-sigma and correlation of the base parameters, in `[uncertainty]`'s
    units: relative for a multiplier (of its fitted value), in its unit for a shift."""
    cov = np.linalg.pinv(information)[:n_core, :n_core]
    core = list(names[:n_core])
    rel = np.array(
        [
            1.0 if is_shift(n) else 1.0 / max(abs(v), 1e-9)
            for n, v in zip(core, x[:n_core].tolist(), strict=True)
        ]
    )
    return _std_corr(cov * np.outer(rel, rel), core)


def stage_names(stage: str) -> tuple[str, ...]:
    return tuple(p.name for p in cp.PARAMETERS if p.stage == stage)


def joint_names(setup: Setup) -> list[str]:
    """The base parameters of the stages the setup runs, in PARAMETERS order."""
    stages = setup.stages()
    return [p.name for p in cp.PARAMETERS if p.stage in stages]


def calibrate_staged(
    setup: Setup,
    recs: Sequence[Recording],
    start: Mapping[str, float] | None = None,
    effects: Sequence[Effect] = (),
    starts: int = 3,
    max_nfev: int = 30,
) -> tuple[dict[str, float], list[FitResult]]:
    """Warm-up, hot, thermostat (and the reference stage with reference channels), then all
    parameters jointly (with the effects' parameters)."""
    values = dict(start or cp.defaults())
    stages = []
    eff = tuple(effects)
    for stage in setup.stages():
        n_starts = starts if stage == "warmup" else 1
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
    names = joint_names(setup)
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
