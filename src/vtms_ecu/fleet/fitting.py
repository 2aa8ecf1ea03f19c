"""One vehicle fitted to many recordings: the residuals of all recordings stacked in one problem.

The model variants, the per-recording prediction, the parameters with their bounds, the residual
analysis and the vehicle-file writer are those of `vtms_ecu.calibration`; this module only
distributes them. The per-recording pieces (`load_fit_data`, `recording_residual`,
`recording_prediction`) are plain functions that run as Dask tasks; `FleetProblem` submits one
task per recording and parameter set and stacks what comes back. A finite-difference Jacobian is
one batch of (parameters + 1) x recordings independent simulations: where a cluster pays.

The fleet fit adjusts FLEET_PARAMETERS jointly over all recordings (one stage: many trips
together constrain warm-up and hot behaviour at once) plus the parameters of the effects under
test; the single-recording `vtms-ecu calibrate` runs the thesis's stages one after the other.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from vtms_ecu.calibration import fit as cf
from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration.data import Recording
from vtms_ecu.errors import DataError
from vtms_ecu.fleet.spec import RecordingSpec
from vtms_ecu.fleet.tasks import cached_vehicle
from vtms_ecu.model.effects import EFFECTS, Effect

if TYPE_CHECKING:
    from distributed import Client

CHANNEL = "coolant_engine_out_degC"
FLEET_PARAMETERS = (
    "heat_input_scale",
    "htc_coolant",
    "radiator_ua",
    "ambient_loss",
    "thermostat_offset_K",
)
DIVERGED_K = 1e3  # residual of a parameter set whose run is not finite: large, never chosen


def load_fit_data(spec: RecordingSpec) -> Recording:
    """A task: read one recording (on the worker, from shared storage) for the fit."""
    from vtms_ecu.calibration.data import read_recording

    preset = None if spec.preset == "can" else spec.preset
    rec = read_recording(spec.path, preset, cached_vehicle(spec.vehicle))
    measured = rec.measured_K.get(CHANNEL)
    if measured is None or np.isfinite(measured).sum() < 10:
        raise DataError(f"{spec.path}: fewer than 10 measured coolant engine-out samples")
    return dataclasses.replace(rec, name=spec.id)


def _grid(setup: cf.Setup, rec: Recording) -> tuple[np.ndarray, np.ndarray]:
    t = rec.trace.time_s
    grid = np.arange(t[0], t[-1] + 1e-9, setup.spacing_s)
    measured = np.interp(grid, t, rec.measured_K[CHANNEL])
    return grid, measured


def recording_residual(setup: cf.Setup, cand: cf.Candidate, rec: Recording) -> np.ndarray:
    """A task: model minus measured coolant engine-out [K] on the fit grid of one recording."""
    pred = cf.predict(setup, cand, rec)
    grid, measured = _grid(setup, rec)
    ok = np.isfinite(measured)
    res = (np.interp(grid, rec.trace.time_s, pred.model_K[CHANNEL]) - measured)[ok]
    return np.where(np.isfinite(res), res, DIVERGED_K)


def recording_prediction(setup: cf.Setup, cand: cf.Candidate, rec: Recording) -> cf.Prediction:
    """A task: the full prediction (for the residual analysis and the metrics)."""
    return cf.predict(setup, cand, rec)


class FleetProblem:
    """The stacked residual of many recordings, each simulation a task on the cluster."""

    def __init__(self, client: Client, data: list[Any], setup: cf.Setup):
        self.client = client
        self.data = data  # futures of Recording, held on the workers
        self.setup = client.scatter(setup, broadcast=True)
        self.evaluations = 0

    def residuals(self, candidates: list[cf.Candidate]) -> list[list[np.ndarray]]:
        """Per candidate, per recording: all (candidate, recording) pairs in one batch."""
        futures = [
            [
                self.client.submit(recording_residual, self.setup, c, d, pure=False)
                for d in self.data
            ]
            for c in candidates
        ]
        self.evaluations += len(candidates) * len(self.data)
        return self.client.gather(futures)  # type: ignore[no-any-return]

    def predictions(self, cand: cf.Candidate) -> list[cf.Prediction]:
        futures = [
            self.client.submit(recording_prediction, self.setup, cand, d, pure=False)
            for d in self.data
        ]
        self.evaluations += len(self.data)
        return self.client.gather(futures)  # type: ignore[no-any-return]

    def rmse_K(self, cand: cf.Candidate) -> float:
        res = np.concatenate(self.residuals([cand])[0])
        return float(np.sqrt(np.mean(res**2)))


@dataclass(frozen=True)
class FitResult:
    candidate: cf.Candidate
    cost: float  # 0.5 * sum of squared residuals [K^2]
    samples: int
    std: dict[str, float | None]
    correlation: list[list[float]]
    evaluations: int

    @property
    def rmse_K(self) -> float:
        return math.sqrt(2 * self.cost / self.samples) if self.samples else float("nan")

    def bic(self) -> float:
        """Bayesian information criterion of the fit (Gaussian residuals)."""
        k = len(self.std)
        return self.samples * math.log(2 * self.cost / self.samples) + k * math.log(self.samples)


def start_candidate() -> cf.Candidate:
    return cf.Candidate(cp.defaults())


def fit(
    problem: FleetProblem,
    start: cf.Candidate,
    effect_names: tuple[str, ...] = (),
    max_nfev: int = 12,
) -> FitResult:
    """Bounded least squares on the stacked residuals (scipy's trf), Jacobian on the cluster.

    The effects of `start` stay at their values unless named in `effect_names`; effects named
    there start from their library start values or from `start`'s.
    """
    from scipy.optimize import least_squares

    names = list(FLEET_PARAMETERS)
    lo = [cp.BY_NAME[n].lo for n in names]
    hi = [cp.BY_NAME[n].hi for n in names]
    x0 = [float(start.values[n]) for n in names]
    scale = [max(0.1, (cp.BY_NAME[n].hi - cp.BY_NAME[n].lo) / 20.0) for n in names]
    given = {e.name: e for e in start.effects}
    fixed = [e for e in start.effects if e.name not in effect_names]
    for name in effect_names:
        cls = EFFECTS[name]
        values = given[name].values if name in given else cls.start().values
        for p, v in zip(cls.parameters, values, strict=True):
            names.append(f"{name}.{p.name}")
            lo.append(p.lo)
            hi.append(p.hi)
            x0.append(v)
            scale.append(p.scale)
    s = np.array(scale)
    lo_z, hi_z = np.array(lo) / s, np.array(hi) / s
    n_base = len(FLEET_PARAMETERS)

    def candidate(z: np.ndarray) -> cf.Candidate:
        x = np.clip(z, lo_z, hi_z) * s
        values = {**start.values, **dict(zip(names[:n_base], x[:n_base].tolist(), strict=True))}
        effects: list[Effect] = list(fixed)
        i = n_base
        for name in effect_names:
            n = len(EFFECTS[name].parameters)
            effects.append(EFFECTS[name](tuple(float(v) for v in x[i : i + n])))
            i += n
        return cf.Candidate(values, tuple(effects))

    last: dict[bytes, np.ndarray] = {}

    def fun(z: np.ndarray) -> np.ndarray:
        key = z.tobytes()
        if key not in last:
            last.clear()
            last[key] = np.concatenate(problem.residuals([candidate(z)])[0])
        return last[key]

    def jac(z: np.ndarray) -> np.ndarray:
        f0 = fun(z)
        steps = np.where(z + 1e-2 <= hi_z, 1e-2, -1e-2)  # forward, backward at an upper bound
        shifted = [z + np.eye(len(z))[j] * steps[j] for j in range(len(z))]
        columns = problem.residuals([candidate(x) for x in shifted])
        return np.column_stack(
            [(np.concatenate(c) - f0) / h for c, h in zip(columns, steps, strict=True)]
        )

    z0 = np.clip(np.array(x0) / s, lo_z, hi_z)
    before = problem.evaluations
    sol = least_squares(
        fun, z0, jac=jac, bounds=(lo_z, hi_z), method="trf", max_nfev=max_nfev, x_scale=1.0
    )
    best = candidate(sol.x)
    residual = fun(sol.x)
    std, corr = _uncertainty(sol.jac, residual, s)
    return FitResult(
        candidate=best,
        cost=float(0.5 * residual @ residual),
        samples=len(residual),
        std=dict(zip(names, std, strict=True)),
        correlation=corr,
        evaluations=problem.evaluations - before,
    )


def _uncertainty(
    jac: np.ndarray, residual: np.ndarray, scale: np.ndarray
) -> tuple[list[float | None], list[list[float]]]:
    """Standard deviations and correlations from the Jacobian (Gauss-Newton covariance)."""
    n, k = jac.shape
    s2 = float(residual @ residual) / max(n - k, 1)
    try:
        cov = np.linalg.inv(jac.T @ jac) * s2
    except np.linalg.LinAlgError:
        return [None] * k, [[float("nan")] * k for _ in range(k)]
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd, sd)
    return [float(v) for v in sd * scale], [[float(c) for c in row] for row in corr]


def as_dict(cand: cf.Candidate) -> dict[str, float]:
    """The fitted values by name, effects' parameters as `<effect>.<parameter>`."""
    out = {n: float(cand.values[n]) for n in FLEET_PARAMETERS}
    for e in cand.effects:
        out.update({f"{e.name}.{k}": v for k, v in e.as_dict().items()})
    return out
