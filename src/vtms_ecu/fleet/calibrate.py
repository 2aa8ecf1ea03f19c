"""Fleet calibration: fit one vehicle to many recordings, trace the pooled residual, add effects.

1. The parameters (fitting.FLEET_PARAMETERS, defined with their bounds in
   `vtms_ecu.calibration.parameters`) are fitted to the stacked residuals of the calibration
   recordings.
2. The pooled residual of all calibration recordings goes through the residual analysis of
   `vtms_ecu.calibration.residuals` (correlation of the residual and of the missing heat flow it
   implies with every signal and model state): an effect common to the fleet shows even where
   each trip alone is too noisy.
3. Each effect of the library is added in turn, re-fitted and scored on the validation
   recordings; the best is kept if it lowers the validation RMSE by MIN_GAIN_FRACTION and
   MIN_GAIN_K and the calibration BIC. Repeat for at most `rounds`.
4. Per-recording errors before (the vehicle file as given) and after (the fit), the fitted
   vehicle file (written by `vtms_ecu.calibration.vehicle_file`), report.json in DIR.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from vtms_ecu.calibration import fit as cf
from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration.consistency import recording_heat, summarise
from vtms_ecu.calibration.residuals import analyse
from vtms_ecu.calibration.vehicle_file import read_mapping, solid_cp, write_vehicle
from vtms_ecu.fleet import fitting
from vtms_ecu.fleet.fitting import CHANNEL, FitResult, FleetProblem
from vtms_ecu.fleet.spec import RecordingSpec
from vtms_ecu.fleet.tasks import WARM_DEGC, ZERO_DEGC_K
from vtms_ecu.model.effects import EFFECTS
from vtms_ecu.vehicle import load_vehicle, reference_vehicle_path

if TYPE_CHECKING:
    import pandas as pd
    from distributed import Client

log = logging.getLogger(__name__)

# An effect must earn its place: 10 % and 0.05 K less validation RMSE (about the sensor's
# noise and quantisation), and a lower BIC on the calibration data.
MIN_GAIN_FRACTION = 0.10
MIN_GAIN_K = 0.05

Progress = Callable[[str], None]


@dataclass
class FleetCalibration:
    vehicle_path: Path
    calibration: list[str]
    validation: list[str]
    failed: dict[str, str]
    baseline: cf.Candidate
    final: FitResult
    suspects: list[dict[str, object]]
    effects_tested: list[dict[str, object]] = field(default_factory=list)
    errors: pd.DataFrame | None = None
    evaluations: int = 0
    consistency: dict[str, object] | None = None  # calibration.consistency.summarise


def split(specs: list[RecordingSpec], validate_every: int = 3) -> tuple[list, list]:
    """Without explicit validation recordings every third one (in job order) is held out."""
    val = [s for i, s in enumerate(specs) if i % validate_every == validate_every - 1]
    cal = [s for s in specs if s not in val]
    return cal, val


def calibrate_fleet(
    client: Client,
    calibration: list[RecordingSpec],
    validation: list[RecordingSpec],
    dt_s: float = 2.0,
    rounds: int = 2,
    effects: tuple[str, ...] | None = None,
    max_nfev: int = 12,
    progress: Progress | None = None,
) -> FleetCalibration:
    """The whole loop; every simulation of every recording is a task on `client`."""
    say = progress or (lambda text: log.info("%s", text))
    vehicles = {s.vehicle for s in (*calibration, *validation)}
    if len(vehicles) != 1:
        raise ValueError("fleet calibration fits one vehicle file: the recordings name several")
    vehicle_path = Path(vehicles.pop() or reference_vehicle_path())
    vehicle = load_vehicle(vehicle_path)
    if vehicle.effects:
        raise ValueError(f"{vehicle_path}: already carries effects; start from the base file")
    setup = cf.Setup(
        base=dataclasses.replace(vehicle.thermal, effects=()),
        solid_cp=solid_cp(read_mapping(vehicle_path)),
        dt_s=dt_s,
        channels=(CHANNEL,),
    )
    loaded = {
        s.id: client.submit(fitting.load_fit_data, s, pure=False)
        for s in (*calibration, *validation)
    }
    failed: dict[str, str] = {}
    for rid, fut in loaded.items():
        exc = fut.exception()
        if exc is not None:
            failed[rid] = f"{type(exc).__name__}: {exc}"
            log.warning("recording %s left out of the calibration: %s", rid, failed[rid])
    cal_ids = [s.id for s in calibration if s.id not in failed]
    val_ids = [s.id for s in validation if s.id not in failed]
    if not cal_ids:
        raise ValueError("no usable calibration recording")
    cal = FleetProblem(client, [loaded[i] for i in cal_ids], setup)
    val = FleetProblem(client, [loaded[i] for i in val_ids], setup)
    start = fitting.start_candidate()

    def val_rmse(c: cf.Candidate, fallback: float) -> float:
        return val.rmse_K(c) if val_ids else fallback

    say(f"fit of {len(fitting.FLEET_PARAMETERS)} parameters on {len(cal_ids)} recordings")
    current = fitting.fit(cal, start, max_nfev=2 * max_nfev)
    current_val = val_rmse(current.candidate, current.rmse_K)
    capacity = cp.apply(setup.base, current.candidate.values, setup.solid_cp).capacity_J_per_K
    found, _ = analyse(cal.predictions(current.candidate), CHANNEL, capacity)
    say(f"fit: calibration RMSE {current.rmse_K:.3f} K, validation {current_val:.3f} K")
    tested: list[dict[str, object]] = []
    added: tuple[str, ...] = ()
    for rnd in range(1, rounds + 1):
        # The same fit without a new effect, from where the last one stopped: an effect is
        # judged against what more iterations alone give, never against an unfinished fit.
        again = fitting.fit(cal, current.candidate, added, max_nfev=max_nfev)
        again_val = val_rmse(again.candidate, again.rmse_K)
        if again_val < current_val:
            current, current_val = again, again_val
        scores = []
        for name in effects if effects is not None else tuple(EFFECTS):
            if name in added:
                continue
            trial = fitting.fit(cal, current.candidate, (*added, name), max_nfev=max_nfev)
            trial_val = val_rmse(trial.candidate, trial.rmse_K)
            gain = current_val - trial_val
            ok = (
                gain >= MIN_GAIN_K
                and gain >= MIN_GAIN_FRACTION * current_val
                and trial.bic() < current.bic()
            )
            row = {
                "round": rnd,
                "name": name,
                "depends_on": list(EFFECTS[name].depends_on),
                "validation_rmse_K": trial_val,
                "score": gain,
                "bic": trial.bic(),
                "significant": ok,
                "accepted": False,
            }
            tested.append(row)
            scores.append((trial_val, name, trial, row, ok))
            say(f"round {rnd}: {name:22s} validation RMSE {trial_val:.3f} K (gain {gain:+.3f} K)")
        good = sorted((s for s in scores if s[4]), key=lambda s: s[0])
        if not good:
            break
        best_val, best_name, best_fit, best_row, _ = good[0]
        best_row["accepted"] = True
        added = (*added, best_name)
        current, current_val = best_fit, best_val
        say(f"round {rnd}: added {best_name}")
    result = FleetCalibration(
        vehicle_path=vehicle_path,
        calibration=cal_ids,
        validation=val_ids,
        failed=failed,
        baseline=start,
        final=current,
        suspects=[s.as_dict() for s in found],
        effects_tested=tested,
    )
    everything = FleetProblem(client, [loaded[i] for i in (*cal_ids, *val_ids)], setup)
    result.errors = error_table(everything, cal_ids, val_ids, start, current.candidate)
    result.evaluations = cal.evaluations + val.evaluations + everything.evaluations
    # Do the recordings agree? Each one's own warm-up heat, one task per recording.
    heat = [
        client.submit(recording_heat, setup, current.candidate, loaded[i], CHANNEL, pure=False)
        for i in (*cal_ids, *val_ids)
    ]
    result.consistency = summarise(client.gather(heat))
    return result


def error_table(
    problem: FleetProblem,
    cal_ids: list[str],
    val_ids: list[str],
    before: cf.Candidate,
    after: cf.Candidate,
) -> pd.DataFrame:
    """Per recording: RMSE, MAE, max error and warm-up time before and after the calibration."""
    import pandas as pd

    rows: list[dict[str, object]] = []
    for rid in (*cal_ids, *val_ids):
        rows.append({"recording": rid, "role": "calibration" if rid in cal_ids else "validation"})
    for tag, cand in (("before", before), ("after", after)):
        for row, pred in zip(rows, problem.predictions(cand), strict=True):
            m = cf.metrics([pred], [CHANNEL]).get(CHANNEL, {})
            row[f"rmse_K_{tag}"] = m.get("rmse_K", math.nan)
            row[f"mae_K_{tag}"] = m.get("mae_K", math.nan)
            row[f"max_abs_K_{tag}"] = m.get("max_abs_K", math.nan)
            t = pred.recording.trace.time_s
            level = WARM_DEGC + ZERO_DEGC_K
            row[f"warmup_model_s_{tag}"] = cf.time_to_K(t, pred.model_K[CHANNEL], level)
            if tag == "before":
                measured = np.nan_to_num(pred.recording.measured_K[CHANNEL], nan=-1.0)
                row["warmup_measured_s"] = cf.time_to_K(t, measured, level)
    return pd.DataFrame(rows)


def metrics(errors: pd.DataFrame, tag: str) -> dict[str, dict[str, dict[str, float]]]:
    """Per role: the pooled figures over its recordings (RMSE pooled by the mean square)."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for role, group in errors.groupby("role"):
        out[str(role)] = {
            CHANNEL: {
                "rmse_K": float(math.sqrt((group[f"rmse_K_{tag}"] ** 2).mean())),
                "mae_K": float(group[f"mae_K_{tag}"].mean()),
                "max_abs_K": float(group[f"max_abs_K_{tag}"].max()),
            }
        }
    return out


def write_results(result: FleetCalibration, out: Path) -> dict[str, object]:
    """report.json, errors.csv and the fitted vehicle file in `out`."""
    out.mkdir(parents=True, exist_ok=True)
    assert result.errors is not None
    result.errors.to_csv(out / "errors.csv", index=False, float_format="%.4f")
    final = result.final
    vehicle_file = out / f"{result.vehicle_path.stem}_fleet.toml"
    write_vehicle(
        vehicle_file,
        read_mapping(result.vehicle_path),
        final.candidate.values,
        final.candidate.effects,
        f"Calibrated from {result.vehicle_path.name} by vtms-ecu fleet calibrate on "
        f"{len(result.calibration)} recordings.\nSee report.json beside it.",
    )
    load_vehicle(vehicle_file)  # what simulate and the daemon will read: fail here, not there
    report: dict[str, object] = {
        "channels": [CHANNEL],
        "datasets": {"calibration": result.calibration, "validation": result.validation},
        "failed": result.failed,
        "baseline": {
            "parameters": fitting.as_dict(result.baseline),
            "metrics": metrics(result.errors, "before"),
        },
        "final": {
            "parameters": fitting.as_dict(final.candidate),
            "std": final.std,
            "correlation": final.correlation,
            "metrics": metrics(result.errors, "after"),
        },
        "suspects": result.suspects,
        "effects_tested": result.effects_tested,
        "effects_added": [
            {
                "name": e.name,
                "depends_on": list(e.depends_on),
                "acts_on": e.acts_on,
                "parameters": e.as_dict(),
            }
            for e in final.candidate.effects
        ],
        "recording_consistency": result.consistency,
        "vehicle_file": str(vehicle_file),
        "simulations": result.evaluations,
    }
    (out / "report.json").write_text(json.dumps(report, indent=2, default=_json) + "\n")
    return report


def _json(value: object) -> object:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return str(value)
