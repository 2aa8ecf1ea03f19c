"""The calibration loop: calibrate, analyse the residual, try the effect library, repeat.

Each round tries every effect not yet in the model: it is added at its start values and
re-fitted on the calibration data together with the base parameters the effect trades
against, then scored on the validation data. The score is an information criterion (BIC)
over the validation residual,

    score = n_eff * ln(rmse_new^2 / rmse_now^2) + k * ln(n_eff),

with n_eff the validation time over the residual's correlation time (one sample a minute;
successive samples of a slow temperature are not independent) and k the effect's parameter
count. The best candidate is accepted only if its score is negative *and* it lowers the
validation RMSE by at least MIN_GAIN (relative) and MIN_GAIN_K (absolute, above the sensor
noise): noise never earns an effect. The loop stops when no candidate is accepted.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from vtms_ecu.calibration import fit as ft
from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration.data import Recording
from vtms_ecu.calibration.residuals import Suspect, analyse, effect_support
from vtms_ecu.model.effects import EFFECTS, Effect

log = logging.getLogger(__name__)

CORRELATION_TIME_S = 60.0
MIN_GAIN = 0.10  # relative drop of the validation RMSE an effect must bring
MIN_GAIN_K = 0.05  # and absolute: above the noise of a good coolant sensor
MAX_ROUNDS = 3
SHORTLIST = 3  # candidates per round refitted in full after the linearised screening
# Base parameters re-fitted with each candidate: those an added effect trades against.
REFIT_WITH = ("heat_input_scale", "radiator_ua", "thermostat_offset_K")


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


def _val_rmse(setup: ft.Setup, cand: ft.Candidate, val: Sequence[Recording], ch: str) -> float:
    m = ft.metrics(ft.predict_all(setup, cand, val), [ch])
    return m[ch]["rmse_K"] if ch in m else math.nan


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
    out = {}
    for name in names:
        cls = EFFECTS[name]
        cols = []
        for i, p in enumerate(cls.parameters):
            vals = [q.lo for q in cls.parameters]
            vals[i] = min(p.lo + p.scale, p.hi)
            on = ft.Candidate(current.values, (*current.effects, cls(tuple(vals))))
            r_on = ft.plan_residuals(setup, plan, on)
            if r_on.shape != f0.shape:
                cols = []
                break
            cols.append((r_on - f0) / (vals[i] - p.lo))
        if not cols:
            out[name] = math.nan
            continue
        a = np.column_stack([r0.jac, *cols])
        lo = np.full(a.shape[1], -np.inf)
        lo[r0.jac.shape[1] :] = 0.0  # an effect cannot run backwards
        sol = lsq_linear(a, -f0, bounds=(lo, np.full(a.shape[1], np.inf)))
        out[name] = float(np.sqrt(np.mean((f0 + a @ sol.x) ** 2)))
    return dict(sorted(out.items(), key=lambda kv: kv[1] if math.isfinite(kv[1]) else 1e9))


def n_effective(val: Sequence[Recording]) -> float:
    return max(sum(r.duration_s for r in val) / CORRELATION_TIME_S, 2.0)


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
    now = _val_rmse(setup, current, val, ch)
    say(f"baseline: validation rmse {now:.3f} K")
    n_eff = n_effective(val)
    names = list(candidates or EFFECTS)
    # Try the effects the residual points at first (the order only matters for ties).
    names.sort(key=lambda n: -support.get(n, 0.0))
    out = LoopResult(baseline, baseline, stages, None, suspects, support)
    core_names = [n for n in REFIT_WITH if n in cp.BY_NAME]
    for rnd in range(1, max_rounds + 1):
        # The reference of the round: the current model re-fitted exactly as each candidate
        # will be, so that a candidate is credited only for what its effect adds.
        r0 = ft.fit(setup, cal, "all", core_names, current.values, current.effects, True, 1,
                    candidate_nfev)  # fmt: skip
        null = ft.Candidate(*ft.split_values(r0.values, current.effects))
        null_rmse = _val_rmse(setup, null, val, ch)
        if null_rmse < now:
            current, now = null, null_rmse
        best: tuple[float, float, ft.Candidate, Effect] | None = None
        open_names = [n for n in names if not any(e.name == n for e in current.effects)]
        screened = screen(setup, cal, r0, null, open_names)
        for name, pred_rmse in screened.items():
            say(f"round {rnd}: {name:22s} screened: calibration rmse -> {pred_rmse:.3f} K")
        # Only candidates whose linearised gain could reach the threshold are refitted.
        shortlist = [n for n, v in screened.items() if v <= r0.rmse_K * (1 - MIN_GAIN / 2)]
        for name in names:
            if name in screened and name not in shortlist:
                out.tested.append({
                    "round": rnd, "name": name, "depends_on": list(EFFECTS[name].depends_on),
                    "screen_rmse_K": round(screened[name], 4), "validation_rmse_K": None,
                    "score": None, "significant": False, "accepted": False,
                })  # fmt: skip
        for name in shortlist[:SHORTLIST]:
            effect = EFFECTS[name].start()
            effs = (*current.effects, effect)
            r = ft.fit(setup, cal, "all", core_names, current.values, effs, True, 1,
                       candidate_nfev)  # fmt: skip
            core, fitted = ft.split_values(r.values, effs)
            # The effects already added are refitted with the candidate.
            cand = ft.Candidate({**current.values, **core}, fitted)
            rmse = _val_rmse(setup, cand, val, ch)
            k = len(effect.parameters)
            score = n_eff * math.log(max(rmse, 1e-6) ** 2 / max(now, 1e-6) ** 2) + k * math.log(
                n_eff
            )
            # The candidate nests the current model: a fit that does not lower the
            # calibration residual has not found the effect, whatever validation says.
            fits_better = r.rmse_K <= r0.rmse_K * (1 - MIN_GAIN / 2)
            significant = (
                fits_better
                and score < 0
                and rmse <= now * (1 - MIN_GAIN)
                and now - rmse >= MIN_GAIN_K
            )
            row: dict[str, object] = {
                "round": rnd,
                "name": name,
                "depends_on": list(EFFECTS[name].depends_on),
                "screen_rmse_K": round(screened[name], 4),
                "validation_rmse_K": round(rmse, 4),
                "calibration_rmse_K": round(r.rmse_K, 4),
                "score": round(score, 3),
                "significant": significant,
                "accepted": False,
                "parameters": fitted[-1].as_dict(),
            }
            out.tested.append(row)
            say(f"round {rnd}: {name:22s} validation rmse {rmse:.3f} K score {score:+.1f}")
            if significant and (best is None or score < best[0]):
                best = (score, rmse, cand, fitted[-1])
        if best is None:
            break
        score, rmse, cand, effect = best
        for row in out.tested:
            if row["round"] == rnd and row["name"] == effect.name:
                row["accepted"] = True
        say(f"round {rnd}: added {effect.name} (validation rmse {now:.3f} -> {rmse:.3f} K)")
        current, now = cand, rmse
        out.added.append(effect)
    if current.effects:
        # A last joint fit of every base parameter with all the effects.
        r = ft.fit(setup, cal, "all", [p.name for p in cp.PARAMETERS], current.values,
                   current.effects, True, 1, max_nfev)  # fmt: skip
        core, fitted = ft.split_values(r.values, current.effects)
        refit = ft.Candidate(core, fitted)
        if _val_rmse(setup, refit, val, ch) <= now:
            current = refit
        out.final_fit = r
        out.added = list(current.effects)
    else:
        out.final_fit = stages[-1]
    out.final = current
    return out
