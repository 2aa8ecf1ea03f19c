"""Fleet calibration: fit one vehicle to many recordings, trace the pooled residual, add effects.

1. The base parameters (fitting.BASE_PARAMETERS) are fitted to the stacked residuals of the
   calibration recordings.
2. The pooled residual of all calibration recordings is correlated with every signal and model
   state (a ranked list of suspects): an effect common to the fleet shows even where each trip
   alone is too noisy.
3. Each effect of the library is added in turn, re-fitted and scored on the validation
   recordings; the best is kept if it lowers the validation RMSE by MIN_GAIN_FRACTION and
   MIN_GAIN_K and the calibration BIC. Repeat for at most `rounds`.
4. Per-recording errors before (the vehicle file as given) and after (the fit), the fitted
   vehicle file, report.json in DIR.
"""

from __future__ import annotations

import json
import logging
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from vtms_ecu.fleet import fitting
from vtms_ecu.fleet.fitting import BASE_PARAMETERS, Candidate, FitResult, FleetProblem
from vtms_ecu.fleet.spec import RecordingSpec
from vtms_ecu.fleet.tasks import cached_vehicle
from vtms_ecu.model.effects import EFFECTS

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

if TYPE_CHECKING:
    import pandas as pd
    from distributed import Client

log = logging.getLogger(__name__)

CHANNEL = "coolant_engine_out_degC"
# An effect must earn its place: 10 % and 0.05 K less validation RMSE (about the sensor's
# noise and quantisation), and a lower BIC on the calibration data.
MIN_GAIN_FRACTION = 0.10
MIN_GAIN_K = 0.05

Progress = Callable[[str], None]


@dataclass
class FleetCalibration:
    calibration: list[str]
    validation: list[str]
    failed: dict[str, str]
    baseline: Candidate
    final: FitResult
    suspects: list[dict[str, object]]
    effects_tested: list[dict[str, object]] = field(default_factory=list)
    errors: pd.DataFrame | None = None
    evaluations: int = 0


def split(specs: list[RecordingSpec], validate_every: int = 3) -> tuple[list, list]:
    """Without explicit validation recordings every third one (in job order) is held out."""
    val = [s for i, s in enumerate(specs) if i % validate_every == validate_every - 1]
    cal = [s for s in specs if s not in val]
    return cal, val


def calibrate_fleet(
    client: Client,
    calibration: list[RecordingSpec],
    validation: list[RecordingSpec],
    dt_s: float | None = None,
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
    vehicle = cached_vehicle(vehicles.pop())
    dt = dt_s or vehicle.dt_s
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
    cal = FleetProblem(client, [loaded[i] for i in cal_ids], vehicle.thermal, dt)
    val = FleetProblem(client, [loaded[i] for i in val_ids], vehicle.thermal, dt)
    start = Candidate(tuple(p.start for p in BASE_PARAMETERS))

    say(f"fit of {len(BASE_PARAMETERS)} base parameters on {len(cal_ids)} recordings")
    current = fitting.fit(cal, start, max_nfev=2 * max_nfev)
    current_val = _rmse(val, current.candidate) if val_ids else current.rmse_K
    pooled = cal.signals(current.candidate)
    found_suspects = fitting.suspects(pooled)
    say(f"base fit: calibration RMSE {current.rmse_K:.3f} K, validation {current_val:.3f} K")
    tested: list[dict[str, object]] = []
    added: tuple[str, ...] = ()
    for rnd in range(1, rounds + 1):
        # The same fit without a new effect, from where the last one stopped: an effect is
        # judged against what more iterations alone would give, never against an unfinished fit.
        again = fitting.fit(cal, current.candidate, added, max_nfev=max_nfev)
        again_val = _rmse(val, again.candidate) if val_ids else again.rmse_K
        if again_val < current_val:
            current, current_val = again, again_val
        scores = []
        for name in effects if effects is not None else tuple(EFFECTS):
            if name in added:
                continue
            trial = fitting.fit(cal, current.candidate, (*added, name), max_nfev=max_nfev)
            trial_val = _rmse(val, trial.candidate) if val_ids else trial.rmse_K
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
        calibration=cal_ids,
        validation=val_ids,
        failed=failed,
        baseline=start,
        final=current,
        suspects=found_suspects,
        effects_tested=tested,
        evaluations=cal.evaluations + val.evaluations,
    )
    result.errors = error_table(
        client, loaded, cal_ids, val_ids, vehicle.thermal, dt, start, current.candidate
    )
    return result


def _rmse(problem: FleetProblem, candidate: Candidate) -> float:
    res = np.concatenate(problem.residuals([candidate])[0])
    return float(np.sqrt(np.mean(res**2)))


def error_table(
    client: Client,
    loaded: dict[str, Any],
    cal_ids: list[str],
    val_ids: list[str],
    thermal: Any,
    dt_s: float,
    before: Candidate,
    after: Candidate,
) -> pd.DataFrame:
    """Per recording: RMSE, MAE and max error before and after the calibration."""
    import pandas as pd

    ids = [*cal_ids, *val_ids]
    problem = FleetProblem(client, [loaded[i] for i in ids], thermal, dt_s)
    res_before, res_after = problem.residuals([before, after])
    rows = []
    for i, rid in enumerate(ids):
        row: dict[str, object] = {
            "recording": rid,
            "role": "calibration" if rid in cal_ids else "validation",
        }
        for tag, res in (("before", res_before[i]), ("after", res_after[i])):
            row[f"rmse_K_{tag}"] = float(np.sqrt(np.mean(res**2)))
            row[f"mae_K_{tag}"] = float(np.mean(np.abs(res)))
            row[f"max_abs_K_{tag}"] = float(np.max(np.abs(res)))
        rows.append(row)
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


def write_results(
    result: FleetCalibration, out: Path, vehicle_path: str | None
) -> dict[str, object]:
    """report.json, errors.csv and the fitted vehicle file in `out`."""
    out.mkdir(parents=True, exist_ok=True)
    assert result.errors is not None
    result.errors.to_csv(out / "errors.csv", index=False, float_format="%.4f")
    vehicle_file = out / "vehicle_fitted.toml"
    vehicle_file.write_text(fitted_vehicle_text(vehicle_path, result.final.candidate))
    final = result.final
    report: dict[str, object] = {
        "channels": [CHANNEL],
        "datasets": {"calibration": result.calibration, "validation": result.validation},
        "failed": result.failed,
        "baseline": {
            "parameters": result.baseline.as_dict(),
            "metrics": metrics(result.errors, "before"),
        },
        "final": {
            "parameters": final.candidate.as_dict(),
            "std": final.std,
            "correlation": final.correlation,
            "metrics": metrics(result.errors, "after"),
        },
        "suspects": result.suspects,
        "effects_tested": result.effects_tested,
        "effects_added": [
            {
                "name": name,
                "depends_on": list(EFFECTS[name].depends_on),
                "acts_on": EFFECTS[name].acts_on,
                "parameters": EFFECTS[name](values).as_dict(),
            }
            for name, values in final.candidate.effects
        ],
        "vehicle_file": str(vehicle_file),
        "simulations": result.evaluations,
    }
    (out / "report.json").write_text(json.dumps(report, indent=2, default=_json) + "\n")
    return report


def _json(value: object) -> object:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return str(value)


def fitted_vehicle_text(vehicle_path: str | None, candidate: Candidate) -> str:
    """The vehicle file with the fitted values written in and the added effects appended."""
    from vtms_ecu.vehicle import reference_vehicle_path

    src = Path(vehicle_path) if vehicle_path else reference_vehicle_path()
    data = tomllib.loads(src.read_text(encoding="utf-8"))
    heat, ua, amb, offset = candidate.base
    h = data.setdefault("heat_input", {})
    h["scale"] = float(h.get("scale", 1.0)) * heat
    for key in ("ua_air_ref_W_per_K", "ua_coolant_ref_W_per_K"):
        data["radiator"][key] = float(data["radiator"][key]) * ua
    losses = data["ambient_losses_W_per_K"]
    for key, value in losses.items():
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            losses[key] = float(value) * amb
    for key in ("heating_temps_degC", "cooling_temps_degC"):
        data["thermostat"][key] = [float(v) + offset for v in data["thermostat"][key]]
    effects = list(data.get("effects", []))
    effects += [{"name": n, **EFFECTS[n](v).as_dict()} for n, v in candidate.effects]
    if effects:
        data["effects"] = effects
    header = f"# Fitted by `vtms-ecu fleet calibrate` from {src.name}: {candidate.as_dict()}\n"
    return header + dump_toml(data)


def dump_toml(data: dict[str, Any], prefix: str = "") -> str:
    """A small TOML writer for vehicle files: tables, arrays of tables, scalars and arrays."""
    lines, tables = [], []
    for key, value in data.items():
        if isinstance(value, dict):
            tables.append((key, value, False))
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            tables.append((key, value, True))
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    text = "\n".join(lines) + ("\n" if lines else "")
    for key, value, is_array in tables:
        name = f"{prefix}{key}"
        for item in value if is_array else [value]:
            text += f"\n[[{name}]]\n" if is_array else f"\n[{name}]\n"
            text += dump_toml(item, prefix=f"{name}.")
    return text


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")
