"""The calibration loop: calibrate, analyse the residual, try the effect library, repeat.

Each round screens every effect not yet in the model (a linearised score test on the
calibration data, and a look at the validation data over a coarse grid of sizes for what the
base parameters can mimic there), then adds the best few, each at the best size of a coarse
grid (`profile_start`), and re-fits each on the calibration data stage by stage (`refit`:
warm-up, then thermostat, each stage's base parameters with all effects' parameters, then
all parameters jointly); the round's null model gets the same refit from the same start.
Each is then scored on the validation data (`validation_score`: the RMS over 10-minute
windows of the RMSE, averaged over small jittered draws of the parameters) with an
information criterion (BIC),

    score = n_eff * ln(s_new^2 / s_now^2) + k * ln(n_eff),

with n_eff the validation time over the residual's measured correlation time (at least a
minute; successive samples of a slow temperature are not independent) and k the effect's
parameter count. The best candidate is accepted only if its score is negative *and* it lowers
the validation score by at least MIN_GAIN (relative) and MIN_GAIN_K (absolute, above the
sensor noise), its calibration RMSE is below both the null's and the start's, its plain
validation RMSE does not rise by more than MIN_GAIN_K, and the same refit with the new effect
switched off validates worse by the same minimum gain (the gain is the effect's, not the
refitted base parameters'): noise never earns an effect.

A candidate may also earn its place on the calibration data, where the validation data
cannot tell it from what the base parameters mimic (EGR heat at part load against the heat
input's scale on a validation set of part-load warm-ups): its calibration RMSE must be
CAL_GAIN below the null's with a negative BIC on the calibration residual, the effect
switched off must fit the calibration worse by MIN_GAIN and validate worse by the minimum
gain (the own-gain test above), and the validation may not refute it (its plain RMSE may
not rise, its score not by MIN_GAIN relative or MIN_GAIN_K absolute). A candidate with validation
evidence goes before one with calibration evidence alone. The loop stops when no candidate
is accepted.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field

import numpy as np

from vtms_ecu.calibration import fit as ft
from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration.data import Recording
from vtms_ecu.calibration.parallel import run_many
from vtms_ecu.calibration.residuals import Suspect, acf_sum, analyse, effect_support
from vtms_ecu.model.effects import EFFECTS, Effect
from vtms_ecu.model.linalg import FloatArray

log = logging.getLogger(__name__)

CORRELATION_TIME_S = 60.0
# Relative drop of the validation score an effect must bring: well above the spread between
# refits of the same model from the same start with and without a useless extra parameter
# (2-6 % on the reference plant's proof routes; the hot phase's path dependence, see
# `refit`), so that a candidate's extra free parameter in a rough fit does not earn it.
MIN_GAIN = 0.10
MIN_GAIN_K = 0.1  # and absolute: twice the noise of a good sensor, one 0.1 K step
# Relative drop of the calibration RMSE below the null's for a candidate with calibration
# evidence alone: twice MIN_GAIN. The rough hot phase alone has taken a refit with an effect
# of no size (0.001 W/K of cabin heater, which the own-gain tests reject) 16 % below the
# null on the reference plant's EGR data.
CAL_GAIN = 0.2
MAX_ROUNDS = 3
SHORTLIST = 3  # candidates per round refitted in full after the linearised screening
# Base parameters of the screening's Jacobian: those an added effect trades against most.
REFIT_WITH = ("heat_input_scale", "radiator_ua", "thermostat_offset_K")
# The verdict's validation figure (`validation_score`) is the mean over this many draws of
# the fitted parameters, each moved by a small random step (`JITTER`, the same draws for
# every candidate), of the RMS over windows of SEGMENT_S of each window's RMSE.
DRAWS = 12
SEGMENT_S = 600.0
# Step sizes: multipliers (relative), shifts in their units, effects' parameters (relative).
# Far below what the data pin down, far above the 1e-4 at which the hot phase's trajectory
# (thermostat hysteresis) decorrelates: each draw is an independent sample of that
# path-dependence, and their mean does not rest on one point of a rough surface.
JITTER = {"multiplier": 0.005, "mass_shift": 0.005, "thermostat_offset_K": 0.05, "effect": 0.01,
          "split_speed_exponent": 0.005, "split_load_exponent": 0.005}  # fmt: skip


@dataclass
class LoopResult:
    baseline: ft.Candidate
    final: ft.Candidate
    baseline_stages: list[ft.FitResult]
    final_fit: ft.FitResult | None
    suspects: list[Suspect]
    support: dict[str, float]
    tested: list[dict[str, object]] = field(default_factory=list)
    added: list[Effect] = field(default_factory=list)


def _round(x: float | None) -> float | None:
    return round(x, 4) if x is not None and math.isfinite(x) else None


def _val_rmse(setup: ft.Setup, cand: ft.Candidate, val: Sequence[Recording], ch: str) -> float:
    m = ft.metrics(ft.predict_all(setup, cand, val), [ch])
    return m[ch]["rmse_K"] if ch in m else math.nan


def draws(n: int = DRAWS, seed: int = 0) -> list[dict[str, float]]:
    """Standard-normal numbers per parameter name (base and every library effect's)."""
    keys = [p.name for p in cp.PARAMETERS if p.stage != "reference"]
    keys += [f"{name}.{p.name}" for name, cls in EFFECTS.items() for p in cls.parameters]
    z = np.random.default_rng(seed).standard_normal((n, len(keys)))
    # The reference stage's parameters from a stream of their own: the draws of the others
    # stay what they were before that stage existed.
    ref = [p.name for p in cp.PARAMETERS if p.stage == "reference"]
    z_ref = np.random.default_rng([seed, 1]).standard_normal((n, len(ref)))
    return [
        {**dict(zip(keys, row.tolist(), strict=True)), **dict(zip(ref, r.tolist(), strict=True))}
        for row, r in zip(z, z_ref, strict=True)
    ]


def jittered(
    cand: ft.Candidate, z: dict[str, float], names: Collection[str] | None = None
) -> ft.Candidate:
    """The candidate with every parameter (of `names`, if given) moved by its `JITTER` step
    times z."""
    values = {}
    for k, x in cand.values.items():
        if names is not None and k not in names:
            values[k] = x
        elif k in JITTER:
            values[k] = x + JITTER[k] * z.get(k, 0.0)
        else:
            values[k] = x * math.exp(JITTER["multiplier"] * z.get(k, 0.0))
    effects = []
    for e in cand.effects:
        vals = tuple(
            min(max(v * math.exp(JITTER["effect"] * z.get(f"{e.name}.{p.name}", 0.0)), p.lo), p.hi)
            for p, v in zip(e.parameters, e.values, strict=True)
        )
        effects.append(type(e)(vals))
    return ft.Candidate(values, tuple(effects))


def segment_rmse(setup: ft.Setup, cand: ft.Candidate, val: Sequence[Recording], ch: str) -> float:
    """RMS over the validation's SEGMENT_S windows of each window's RMSE.

    Every window counts once whatever its sample rate, and a short last window not at all.
    Where the thermostat sits inside its hysteresis band for a long stretch (a stop-start
    phase when hot), the level it settles at depends on the opening's history: model and
    plant may sit a kelvin or two apart there for a quarter hour, whatever the parameters;
    `validation_score` averages that over jittered parameter draws. (A median over the
    windows would discount such stretches further, but also every effect that acts only in
    part of the route: the hot-phase effects, and one of two effects in the data.)
    """
    out = []
    for p in ft.predict_all(setup, cand, val):
        if ch not in p.model_K:
            continue
        t = p.recording.trace.time_s
        e = p.model_K[ch] - p.recording.measured_K[ch]
        win = ((t - t[0]) // SEGMENT_S).astype(np.int64)
        step = float(np.median(np.diff(t))) if t.size > 1 else SEGMENT_S
        for w in np.unique(win):
            x = e[(win == w) & np.isfinite(e)]
            if x.size * step >= 0.5 * SEGMENT_S:  # a short last window does not count
                out.append(float(np.sqrt(np.mean(x * x))))
    return float(np.sqrt(np.mean(np.square(out)))) if out else _val_rmse(setup, cand, val, ch)


def _segment_of(shared: tuple[ft.Setup, Sequence[Recording], str], cand: ft.Candidate) -> float:
    return segment_rmse(shared[0], cand, shared[1], shared[2])


def _val_of(shared: tuple[ft.Setup, Sequence[Recording], str], cand: ft.Candidate) -> float:
    return _val_rmse(shared[0], cand, shared[1], shared[2])


def _residuals_of(shared: tuple[ft.Setup, ft.Plan], cand: ft.Candidate) -> FloatArray:
    return ft.plan_residuals(shared[0], shared[1], cand)


def validation_score(
    setup: ft.Setup,
    cand: ft.Candidate,
    val: Sequence[Recording],
    ch: str,
    zs: Sequence[dict[str, float]],
) -> float:
    """The verdict's validation figure: `segment_rmse` averaged over the jittered draws."""
    if not zs:
        return segment_rmse(setup, cand, val, ch)
    fitted = ft.joint_names(setup)
    runs = run_many(
        _segment_of, (setup.for_workers(), val, ch), [jittered(cand, z, fitted) for z in zs]
    )
    return float(np.mean(runs))


def switched_off(cand: ft.Candidate) -> ft.Candidate:
    """The candidate with its newest effect removed and its fitted base values kept."""
    return ft.Candidate(cand.values, cand.effects[:-1])


def cal_rmse(setup: ft.Setup, plan: ft.Plan, cand: ft.Candidate) -> float:
    """Calibration RMSE of a candidate over the whole calibration grid (all stages)."""
    r = ft.plan_residuals(setup, plan, cand)
    return float(np.sqrt(np.mean(r * r))) if r.size else math.nan


# Stages of a candidate's refit: the hot stage is left out (see `refit`).
REFIT_STAGES = ("warmup", "thermostat")
# Sizes of a candidate tried before its refit (`profile_start`): fractions of each
# parameter's range, log-spaced over what the library's effects span in practice, and the
# optimiser's iterations per size.
PROFILE_FRACTIONS = (1 / 32, 1 / 16, 1 / 8, 1 / 4, 1 / 2)
PROFILE_NFEV = 5


def grid_sizes(new: Sequence[Effect]) -> list[tuple[Effect, ...]]:
    """The coarse grid of sizes: the effects' start, then PROFILE_FRACTIONS of their ranges."""
    sizes: list[tuple[Effect, ...]] = [tuple(new)]
    for f in PROFILE_FRACTIONS:
        sizes.append(tuple(
            type(e)(tuple(p.lo + f * (p.hi - p.lo) for p in e.parameters)) for e in new
        ))  # fmt: skip
    return sizes


def validation_probe(
    setup: ft.Setup,
    current: ft.Candidate,
    names: Sequence[str],
    val: Sequence[Recording],
    ch: str,
) -> dict[str, float]:
    """Per candidate: the lowest plain validation RMSE over its grid sizes, nothing refitted.

    The screening's second look, from the validation side. An effect that the base
    parameters mimic on the calibration trips (the baseline has bent them to it) shows
    next to no calibration gain, linearised or not, but its pattern differs where the
    validation trips differ (another ambient, more crawling when hot). Costs one validation
    run per grid size; the full refit and the validation score still decide.
    """
    tried = [
        (name, ft.Candidate(current.values, (*current.effects, *added)))
        for name in names
        for added in grid_sizes((EFFECTS[name].start(),))
    ]
    runs = run_many(_val_of, (setup.for_workers(), val, ch), [cand for _, cand in tried])
    out = dict.fromkeys(names, math.inf)
    for (name, _), rmse in zip(tried, runs, strict=True):
        if math.isfinite(rmse):
            out[name] = min(out[name], rmse)
    return out


def profile_start(
    setup: ft.Setup,
    cal: Sequence[Recording],
    current: ft.Candidate,
    new: Sequence[Effect],
    plan: ft.Plan | None = None,
) -> ft.Candidate:
    """The current model with `new` added at its best size on a coarse grid (a profile).

    At each size (the effects' start, then PROFILE_FRACTIONS of their parameters' ranges)
    the base parameters an effect trades against most (REFIT_WITH) are re-fitted over the
    whole calibration with the effects held; the size with the lowest calibration RMSE wins,
    returned with the current base values (the profile's quick whole-route fit of the
    radiator may land on a spot of the rough hot phase that does not validate; `refit`
    then fits stage by stage from the current values).

    Why a grid: a local refit from the start size alone stalls where the cost is rough (an
    effect that moves the hot phase less than the thermostat band's own path dependence never
    leaves its start). The grid costs about PROFILE_NFEV Jacobians per size.
    """
    return profile(setup, cal, current, new, plan)[0]


def profile(
    setup: ft.Setup,
    cal: Sequence[Recording],
    current: ft.Candidate,
    new: Sequence[Effect],
    plan: ft.Plan | None = None,
) -> tuple[ft.Candidate, ft.Candidate]:
    """`profile_start`'s best size with the current base values, and with its quick fit's.

    With no new effect, the quick fit of the current model alone (the null's profile).
    """
    plan = plan if plan is not None else ft.make_plan(setup, cal, "all")
    core = [n for n in REFIT_WITH if n in cp.BY_NAME]
    best: tuple[float, ft.Candidate] | None = None
    # One size after the other, each fit's Jacobian in the workers: the six fits as one
    # batch (a chunk per process) measured no faster on the 2-core machine.
    for added in grid_sizes(new) if new else [()]:
        effects = (*current.effects, *added)
        r = ft.fit(setup, cal, "all", core, current.values, effects, False, 1, PROFILE_NFEV)
        cand = ft.Candidate({k: v for k, v in r.values.items() if k in cp.BY_NAME}, effects)
        rmse = cal_rmse(setup, plan, cand)
        if best is None or rmse < best[0]:
            best = (rmse, cand)
    assert best is not None
    return ft.Candidate(dict(current.values), best[1].effects), best[1]


def refit(
    setup: ft.Setup,
    cal: Sequence[Recording],
    current: ft.Candidate,
    new: Sequence[Effect],
    max_nfev: int,
) -> ft.Candidate:
    """The current model with `new` effects added, re-fitted; the best of its candidates.

    From `profile`'s best grid size, the warm-up and thermostat stages (`REFIT_STAGES`) each
    refit their own base parameters with every effect's parameters: an effect trades against
    the base parameters of the phase it acts in, and the rough hot phase is a poor guide for
    a fit. Then a joint pass of all parameters from the profile's quick fit finds an effect
    the baseline has spread over several base parameters at once. Returns whichever of the
    start, the stages' results and the joint pass fits the whole calibration best (a stage
    fits its own part of the data and may trade the rest away). The null gets the same refit.
    """
    plan = ft.make_plan(setup, cal, "all")
    current, quick = profile(setup, cal, current, new, plan)
    values, effects = dict(current.values), current.effects
    best = (cal_rmse(setup, plan, current), current)
    for stage in REFIT_STAGES:
        r = ft.fit(setup, cal, stage, ft.stage_names(stage), values, effects, True, 1, max_nfev)
        values, effects = ft.split_values(r.values, effects)
        cand = ft.Candidate(values, effects)
        rmse = cal_rmse(setup, plan, cand)
        if rmse < best[0]:
            best = (rmse, cand)
    r = ft.joint_fit(setup, cal, quick.values, quick.effects, max_nfev)
    cand = ft.Candidate(*ft.split_values(r.values, quick.effects))
    rmse = cal_rmse(setup, plan, cand)
    if rmse < best[0]:
        best = (rmse, cand)
    return best[1]


def screen(
    setup: ft.Setup,
    cal: Sequence[Recording],
    r0: ft.FitResult,
    current: ft.Candidate,
    names: Sequence[str],
) -> dict[str, float]:
    """Linearised gain of each candidate at the current fit (a score test), cheapest first.

    With the Jacobian J of the current fit and one finite-difference column per parameter of
    the candidate (the effect off -> at its typical size), the bounded linear least-squares
    step [J, j] d = -r predicts the calibration RMSE the candidate could reach. Costs one
    run per candidate parameter instead of a full fit. Sorted by the predicted RMSE.
    """
    from scipy.optimize import lsq_linear

    if r0.jac is None or r0.fun is None:
        return {n: math.nan for n in names}
    plan = ft.make_plan(setup, cal, "all")
    f0 = r0.fun
    steps = []  # (name, parameter's step, candidate with the step)
    for name in names:
        cls = EFFECTS[name]
        for i, p in enumerate(cls.parameters):
            vals = [q.lo for q in cls.parameters]
            vals[i] = min(p.lo + p.scale, p.hi)
            on = ft.Candidate(current.values, (*current.effects, cls(tuple(vals))))
            steps.append((name, vals[i] - p.lo, on))
    runs = run_many(_residuals_of, (setup.for_workers(), plan), [on for *_, on in steps])
    out = {}
    for name in names:
        cols: list[FloatArray] = []
        for (n, h, _), r_on in zip(steps, runs, strict=True):
            if n != name:
                continue
            if r_on.shape != f0.shape:
                cols = []
                break
            cols.append((r_on - f0) / h)
        if not cols:
            out[name] = math.nan
            continue
        a = np.column_stack([r0.jac, *cols])
        lo = np.full(a.shape[1], -np.inf)
        lo[r0.jac.shape[1] :] = 0.0  # an effect cannot run backwards
        sol = lsq_linear(a, -f0, bounds=(lo, np.full(a.shape[1], np.inf)))
        out[name] = float(np.sqrt(np.mean((f0 + a @ sol.x) ** 2)))
    return dict(sorted(out.items(), key=lambda kv: kv[1] if math.isfinite(kv[1]) else 1e9))


def n_effective(setup: ft.Setup, cand: ft.Candidate, val: Sequence[Recording], ch: str) -> float:
    """Independent samples in the validation residual of `cand`: time over correlation time.

    The correlation time is measured on the residual itself (twice the integral of its
    autocorrelation up to the first zero), at least CORRELATION_TIME_S: where the thermostat's
    hysteresis holds the model a kelvin off for minutes, those minutes count once.
    """
    total_s, corr_s = 0.0, []
    for p in ft.predict_all(setup, cand, val):
        if ch not in p.model_K:
            continue
        t = p.recording.trace.time_s
        e = p.model_K[ch] - p.recording.measured_K[ch]
        ok = np.isfinite(e)
        e = e[ok] - np.mean(e[ok]) if ok.any() else e[:0]
        total_s += p.recording.duration_s
        if e.size < 3 or float(e @ e) <= 0.0:
            continue
        dt = float(np.median(np.diff(t[ok])))
        corr_s.append(2.0 * acf_sum(e) * dt)
    corr = max(max(corr_s, default=0.0), CORRELATION_TIME_S)
    return max(total_s / corr, 2.0)


@dataclass(frozen=True)
class Figures:
    """What a round measured of one candidate, and the verdict on it (`evidence`).

    Validation figures are `validation_score`s except `plain` (the plain RMSE); `reference_*`
    are the round's current model (its calibration figure the lower of the start's and the
    null refit's), `ablated_*` the candidate with its new effect switched off.
    """

    k: int  # the effect's parameter count
    n_eff: float  # independent samples of the validation residual (`n_effective`)
    n_eff_cal: float  # and of the calibration residual
    score: float
    reference_score: float
    ablated_score: float
    plain: float
    reference_plain: float
    cal: float
    reference_cal: float
    ablated_cal: float

    @property
    def bic(self) -> float:
        """The BIC on the validation score against the current model's (negative: better)."""
        return _bic(self.n_eff, self.score, self.reference_score, self.k)

    @property
    def cal_bic(self) -> float:
        """The same on the calibration RMSE against the null's."""
        return _bic(self.n_eff_cal, self.cal, self.reference_cal, self.k)

    def evidence(self) -> str | None:
        """'validation', 'calibration' (see the module's docstring) or None: not significant."""
        # The gain must be the effect's: the same refit with the new effect switched off
        # must validate worse by the minimum gain. A refit moves the base parameters too,
        # and in the rough hot phase a refit with an effect of next to no size can land on
        # base values that happen to validate better than the null's.
        ablated, score = self.ablated_score, self.score
        own_gain = score <= ablated * (1 - MIN_GAIN) and ablated - score >= MIN_GAIN_K
        # Nor may it make the plain validation RMSE worse by more than the minimum gain: the
        # windowed score discounts a stretch, it must not hide a real loss.
        plain_ok = self.plain <= self.reference_plain + MIN_GAIN_K
        # The candidate nests the current model: a fit that does not lower the calibration
        # residual has not found the effect, whatever validation says.
        if not (own_gain and plain_ok and self.cal < self.reference_cal):
            return None
        now = self.reference_score
        if self.bic < 0 and score <= now * (1 - MIN_GAIN) and now - score >= MIN_GAIN_K:
            return "validation"
        # A large calibration gain, carried by the effect itself, that the validation data
        # do not refute: the plain RMSE does not rise at all, and the score rises by less
        # than either measure of the minimum gain (a loss that would count as a gain the
        # other way refutes it; below that it is the windows' luck in the hot phase, see
        # `refit`).
        if (
            self.cal <= self.reference_cal * (1 - CAL_GAIN)
            and self.cal_bic < 0
            and self.cal <= self.ablated_cal * (1 - MIN_GAIN)
            and score < now * (1 + MIN_GAIN)
            and score < now + MIN_GAIN_K
            and self.plain <= self.reference_plain
        ):
            return "calibration"
        return None


def _bic(n_eff: float, rmse: float, reference: float, k: int) -> float:
    return n_eff * math.log(max(rmse, 1e-6) ** 2 / max(reference, 1e-6) ** 2) + k * math.log(n_eff)


def run_loop(
    setup: ft.Setup,
    cal: Sequence[Recording],
    val: Sequence[Recording],
    candidates: Sequence[str] | None = None,
    max_rounds: int = MAX_ROUNDS,
    starts: int = 2,
    max_nfev: int = 20,
    candidate_nfev: int = 10,
    progress: Callable[[str], None] | None = None,
) -> LoopResult:
    say = progress or (lambda s: log.info("%s", s))
    ch = setup.channels[0]
    values, stages = ft.calibrate_staged(setup, cal, starts=starts, max_nfev=max_nfev)
    baseline = ft.Candidate(values)
    capacity = cp.apply(setup.base, values, setup.solid_cp).capacity_J_per_K
    suspects, _ = analyse(ft.predict_all(setup, baseline, [*cal, *val]), ch, capacity)
    support = effect_support(suspects)
    current = baseline
    zs = draws()
    now = validation_score(setup, current, val, ch, zs)
    say(f"baseline: validation score {now:.3f} K (rmse {_val_rmse(setup, current, val, ch):.3f} K)")
    names = list(candidates or EFFECTS)
    # Try the effects the residual points at first (the order only matters for ties).
    names.sort(key=lambda n: -support.get(n, 0.0))
    out = LoopResult(baseline, baseline, stages, None, suspects, support)
    core_names = [n for n in REFIT_WITH if n in cp.BY_NAME]
    plan = ft.make_plan(setup, cal, "all")
    for rnd in range(1, max_rounds + 1):
        # The Jacobian of the screening: the current model's fit of the parameters an effect
        # trades against most directly.
        r0 = ft.fit(setup, cal, "all", core_names, current.values, current.effects, True, 1,
                    candidate_nfev)  # fmt: skip
        # The reference of the round: the current model re-fitted exactly as each candidate
        # will be, from the same start, so that a candidate is credited only for what its
        # effect adds.
        start = current
        null = refit(setup, cal, start, (), candidate_nfev)
        null_rmse = validation_score(setup, null, val, ch, zs)
        ref_cal = min(cal_rmse(setup, plan, null), cal_rmse(setup, plan, start))
        if null_rmse < now:
            current, now = null, null_rmse
        n_eff = n_effective(setup, current, val, ch)
        n_eff_cal = n_effective(setup, current, cal, ch)
        plain_now = _val_rmse(setup, current, val, ch)
        # ((evidence rank, BIC), evidence, validation score, candidate, its effect)
        best: tuple[tuple[int, float], str, float, ft.Candidate, Effect] | None = None
        open_names = [n for n in names if not any(e.name == n for e in start.effects)]
        screened = screen(setup, cal, r0, start, open_names)
        for name, pred_rmse in screened.items():
            say(f"round {rnd}: {name:22s} screened: calibration rmse -> {pred_rmse:.3f} K")
        # The best few by linearised gain are refitted in full; the validation data decide.
        # (An effect the base parameters can mimic on the calibration trips shows a small
        # calibration gain but a large validation one: no threshold on the screening.)
        shortlist = [n for n, v in screened.items() if math.isfinite(v) and v < r0.rmse_K]
        shortlist = shortlist[:SHORTLIST]
        # One more from the validation side (`validation_probe`), if the validation data
        # point at it by at least the minimum gain at one of its grid sizes.
        probed = validation_probe(
            setup, start, [n for n in screened if n not in shortlist], val, ch
        )
        if probed:
            pick = min(probed, key=lambda n: probed[n])
            gain = plain_now - probed[pick]
            if gain >= MIN_GAIN * plain_now and gain >= MIN_GAIN_K:
                shortlist.append(pick)
                say(f"round {rnd}: {pick:22s} shortlisted by the validation probe "
                    f"({plain_now:.3f} -> {probed[pick]:.3f} K)")  # fmt: skip
        for name in names:
            if name in screened and name not in shortlist:
                out.tested.append({
                    "round": rnd, "name": name, "depends_on": list(EFFECTS[name].depends_on),
                    "screen_rmse_K": round(screened[name], 4),
                    "probe_rmse_K": _round(probed.get(name)), "validation_rmse_K": None,
                    "score": None, "significant": False, "accepted": False,
                })  # fmt: skip
        for name in shortlist:
            # The effects already added are refitted with the candidate. (The refits run one
            # after the other, their Jacobians in the workers: a batch of whole refits, one
            # chunk per process, leaves a process idle whenever the shortlist does not divide
            # evenly, as the Seat's three candidates on two processes did: one at full load,
            # the other at a third.)
            cand = refit(setup, cal, start, (EFFECTS[name].start(),), candidate_nfev)
            added = cand.effects[-1]
            rmse = validation_score(setup, cand, val, ch, zs)
            cand_cal = cal_rmse(setup, plan, cand)
            off = switched_off(cand)
            fig = Figures(
                k=len(added.parameters),
                n_eff=n_eff,
                n_eff_cal=n_eff_cal,
                score=rmse,
                reference_score=now,
                ablated_score=validation_score(setup, off, val, ch, zs),
                plain=_val_rmse(setup, cand, val, ch),
                reference_plain=plain_now,
                cal=cand_cal,
                reference_cal=ref_cal,
                ablated_cal=cal_rmse(setup, plan, off),
            )
            evidence = fig.evidence()
            row: dict[str, object] = {
                "round": rnd,
                "name": name,
                "depends_on": list(EFFECTS[name].depends_on),
                "screen_rmse_K": round(screened[name], 4),
                "probe_rmse_K": _round(probed.get(name)),
                "validation_rmse_K": round(fig.plain, 4),
                "validation_score_K": round(rmse, 4),
                "reference_score_K": round(now, 4),
                "ablated_score_K": round(fig.ablated_score, 4),
                "calibration_rmse_K": round(cand_cal, 4),
                "reference_calibration_rmse_K": round(ref_cal, 4),
                "ablated_calibration_rmse_K": round(fig.ablated_cal, 4),
                "score": round(fig.bic, 3),
                "calibration_score": round(fig.cal_bic, 3),
                "significant": evidence is not None,
                "evidence": evidence,
                "accepted": False,
                "parameters": added.as_dict(),
            }
            out.tested.append(row)
            say(f"round {rnd}: {name:22s} validation score {rmse:.3f} K (reference {now:.3f} K,"
                f" effect off {fig.ablated_score:.3f} K) BIC {fig.bic:+.1f}; calibration"
                f" {cand_cal:.3f} K (null {ref_cal:.3f}, off {fig.ablated_cal:.3f}) BIC"
                f" {fig.cal_bic:+.1f}")  # fmt: skip
            if evidence is not None:
                # Validation evidence first, then the lowest BIC on the data that decided.
                key = (0, fig.bic) if evidence == "validation" else (1, fig.cal_bic)
                if best is None or key < best[0]:
                    best = (key, evidence, rmse, cand, added)
        if best is None:
            break
        _, evidence, rmse, cand, effect = best
        for row in out.tested:
            if row["round"] == rnd and row["name"] == effect.name:
                row["accepted"] = True
        say(
            f"round {rnd}: added {effect.name} on {evidence} evidence"
            f" (validation score {now:.3f} -> {rmse:.3f} K)"
        )
        current, now = cand, rmse
        out.added.append(effect)
    if current.effects:
        # A last joint fit of every base parameter with all the effects.
        r = ft.joint_fit(setup, cal, current.values, current.effects, max_nfev)
        core, fitted = ft.split_values(r.values, current.effects)
        joint = ft.Candidate(core, fitted)
        if validation_score(setup, joint, val, ch, zs) <= now:
            current = joint
        out.final_fit = r
        out.added = list(current.effects)
    else:
        out.final_fit = stages[-1]
    out.final = current
    return out
