"""One vehicle fitted to many recordings: the residuals of all recordings stacked in one problem.

The per-recording pieces are plain functions (`load_fit_data`, `recording_residual`,
`recording_signals`) that run as Dask tasks; `FleetProblem` submits one task per recording and
parameter set and stacks what comes back. A finite-difference Jacobian is one batch of
(parameters + 1) x recordings independent simulations, which is where a cluster pays.

Parameters (in the fit, each scaled by its typical size):
    heat_input_scale     multiplier on the wall heat of the heat-input map
    radiator_ua_scale    multiplier on both radiator conductances (air and coolant side)
    ambient_loss_scale   multiplier on the natural-convection losses to the under-hood air
    thermostat_offset_K  shift of the thermostat's opening curves (heating and cooling)
plus the parameters of the effects (model/effects.py) under test, named `<effect>.<param>`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from vtms_ecu.errors import DataError
from vtms_ecu.fleet.spec import RecordingSpec
from vtms_ecu.fleet.tasks import ZERO_DEGC_K, cached_vehicle, initial_temp_K, trace_from_table
from vtms_ecu.model.effects import EFFECTS, Effect, with_effects
from vtms_ecu.model.params import ENGINE_OUTLET, OIL, ThermalParams

if TYPE_CHECKING:
    import pandas as pd
    from distributed import Client

    from vtms_ecu.model.simulate import Trace


@dataclass(frozen=True)
class Parameter:
    name: str
    lo: float
    hi: float
    start: float
    scale: float  # typical size: the optimiser's unit
    doc: str


BASE_PARAMETERS = (
    Parameter("heat_input_scale", 0.5, 2.0, 1.0, 0.1, "multiplier on the wall heat"),
    Parameter("radiator_ua_scale", 0.3, 3.0, 1.0, 0.2, "multiplier on the radiator UA"),
    Parameter("ambient_loss_scale", 0.2, 5.0, 1.0, 0.5, "multiplier on losses to ambient"),
    Parameter("thermostat_offset_K", -8.0, 8.0, 0.0, 1.0, "thermostat curves shifted by"),
)


@dataclass(frozen=True)
class Candidate:
    """Values of the base parameters plus the effects (name, values) in the model."""

    base: tuple[float, ...]
    effects: tuple[tuple[str, tuple[float, ...]], ...] = ()

    def effect_records(self) -> list[Effect]:
        return [EFFECTS[name](values) for name, values in self.effects]

    def as_dict(self) -> dict[str, float]:
        out = {p.name: v for p, v in zip(BASE_PARAMETERS, self.base, strict=True)}
        for name, values in self.effects:
            for p, v in zip(EFFECTS[name].parameters, values, strict=True):
                out[f"{name}.{p.name}"] = v
        return out


def apply(thermal: ThermalParams, candidate: Candidate) -> tuple[ThermalParams, list[Effect]]:
    """The thermal parameters of a candidate; also its effects that filter the measurement."""
    heat, ua, amb, offset = candidate.base
    r = thermal.radiator
    t = thermal.thermostat
    p = dataclasses.replace(
        thermal,
        heat_input=dataclasses.replace(thermal.heat_input, scale=thermal.heat_input.scale * heat),
        radiator=dataclasses.replace(
            r,
            ua_air_ref_W_per_K=r.ua_air_ref_W_per_K * ua,
            ua_coolant_ref_W_per_K=r.ua_coolant_ref_W_per_K * ua,
        ),
        ambient_W_per_K=tuple(g * amb for g in thermal.ambient_W_per_K),
        thermostat=dataclasses.replace(
            t,
            heating_temps_K=tuple(x + offset for x in t.heating_temps_K),
            cooling_temps_K=tuple(x + offset for x in t.cooling_temps_K),
        ),
        effects=(),
    )
    effects = [*thermal.effects, *candidate.effect_records()]
    return with_effects(p, effects), [e for e in effects if e.filters_measurement]


@dataclass(frozen=True)
class FitData:
    """One recording ready to fit: its trace and the measured coolant at the engine outlet."""

    id: str
    trace: Trace
    time_s: np.ndarray  # samples with a measured value
    measured_K: np.ndarray
    initial_K: float
    table: pd.DataFrame


def load_fit_data(spec: RecordingSpec) -> FitData:
    """A task: read one recording (on the worker, from shared storage)."""
    from vtms_ecu.recordings import read_recording

    table = read_recording(spec.path, spec.preset, cached_vehicle(spec.vehicle))
    if "coolant_engine_out_degC" not in table:
        raise DataError(f"{spec.path}: no measured coolant temperature to fit against")
    m = table["coolant_engine_out_degC"].to_numpy(dtype=np.float64)
    ok = np.isfinite(m)
    if ok.sum() < 10:
        raise DataError(f"{spec.path}: fewer than 10 measured coolant samples")
    return FitData(
        id=spec.id,
        trace=trace_from_table(table),
        time_s=table["time_s"].to_numpy(dtype=np.float64)[ok],
        measured_K=m[ok] + ZERO_DEGC_K,
        initial_K=initial_temp_K(table),
        table=table,
    )


def _simulate(data: FitData, thermal: ThermalParams, candidate: Candidate, dt_s: float):  # type: ignore[no-untyped-def]
    from vtms_ecu.model.network import Model, State
    from vtms_ecu.model.simulate import simulate

    params, filters = apply(thermal, candidate)
    result = simulate(Model(params), data.trace, dt_s, State.uniform(data.initial_K))
    outlet = np.interp(data.time_s, result.time_s, result.temps_K[:, ENGINE_OUTLET])
    for e in filters:
        outlet = e.measure(data.time_s, outlet, e.values)
    return result, outlet


def recording_residual(
    data: FitData, thermal: ThermalParams, candidate: Candidate, dt_s: float
) -> np.ndarray:
    """A task: model minus measured coolant engine-out [K] at the measured samples."""
    _, outlet = _simulate(data, thermal, candidate, dt_s)
    res = outlet - data.measured_K
    if not np.all(np.isfinite(res)):
        return np.full(res.shape, 1e3)  # a diverged parameter set: large, finite, never chosen
    return res


def recording_signals(
    data: FitData, thermal: ThermalParams, candidate: Candidate, dt_s: float
) -> pd.DataFrame:
    """A task: the residual beside every signal and model state it might depend on."""
    import pandas as pd

    result, outlet = _simulate(data, thermal, candidate, dt_s)
    t = data.time_s
    table = data.table.set_index("time_s")
    frame = pd.DataFrame({"time_s": t, "residual_K": outlet - data.measured_K})
    for column in ("vehicle_speed_kmh", "engine_speed_rpm", "bmep_bar", "ambient_temp_degC"):
        frame[column] = np.interp(t, table.index.to_numpy(), table[column].to_numpy())
    frame["coolant_engine_out_degC"] = data.measured_K - ZERO_DEGC_K
    frame["oil_temp_model_degC"] = np.interp(t, result.time_s, result.temps_K[:, OIL]) - 273.15
    frame["thermostat_opening"] = np.interp(t, result.time_s, result.opening)
    running = np.interp(t, table.index.to_numpy(), table["engine_running"].to_numpy())
    frame["engine_off"] = (running < 0.5).astype(float)
    frame["time_since_start_s"] = t - t[0]
    frame.insert(0, "recording", data.id)
    return frame


def suspects(pooled: pd.DataFrame) -> list[dict[str, object]]:
    """Signals ranked by |correlation| with the pooled residual (the fleet's common error)."""
    out = []
    r = pooled["residual_K"].to_numpy()
    for column in pooled.columns:
        if column in ("recording", "time_s", "residual_K"):
            continue
        x = pooled[column].to_numpy(dtype=np.float64)
        if np.std(x) == 0 or np.std(r) == 0:
            continue
        out.append({"signal": column, "correlation": float(np.corrcoef(r, x)[0, 1])})
    return sorted(out, key=lambda s: -abs(float(s["correlation"])))  # type: ignore[arg-type]


class FleetProblem:
    """The stacked residual of many recordings, each simulation a task on the cluster."""

    def __init__(self, client: Client, data: list[Any], thermal: ThermalParams, dt_s: float):
        self.client = client
        self.data = data  # futures of FitData, held on the workers
        self.thermal = client.scatter(thermal, broadcast=True)
        self.dt_s = dt_s
        self.evaluations = 0

    def residuals(self, candidates: list[Candidate]) -> list[list[np.ndarray]]:
        """Per candidate, per recording: all (candidate, recording) pairs in one batch."""
        futures = [
            [
                self.client.submit(
                    recording_residual, d, self.thermal, c, self.dt_s, pure=False, priority=1
                )
                for d in self.data
            ]
            for c in candidates
        ]
        self.evaluations += len(candidates) * len(self.data)
        return self.client.gather(futures)  # type: ignore[no-any-return]

    def signals(self, candidate: Candidate) -> pd.DataFrame:
        import pandas as pd

        futures = [
            self.client.submit(recording_signals, d, self.thermal, candidate, self.dt_s)
            for d in self.data
        ]
        return pd.concat(self.client.gather(futures), ignore_index=True)


@dataclass(frozen=True)
class FitResult:
    candidate: Candidate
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


def fit(
    problem: FleetProblem,
    start: Candidate,
    effect_names: tuple[str, ...] = (),
    max_nfev: int = 12,
) -> FitResult:
    """Bounded least squares on the stacked residuals (scipy's trf), Jacobian on the cluster."""
    from scipy.optimize import least_squares

    params = list(BASE_PARAMETERS)
    values = list(start.base)
    start_effects = dict(start.effects)
    for name in effect_names:
        cls = EFFECTS[name]
        for i, p in enumerate(cls.parameters):
            params.append(Parameter(f"{name}.{p.name}", p.lo, p.hi, p.start, p.scale, p.doc))
            values.append(start_effects[name][i] if name in start_effects else p.start)
    scale = np.array([p.scale for p in params])
    lo = np.array([p.lo for p in params]) / scale
    hi = np.array([p.hi for p in params]) / scale
    n_base = len(BASE_PARAMETERS)

    def candidate(z: np.ndarray) -> Candidate:
        x = np.clip(z, lo, hi) * scale
        effects, i = [], n_base
        for name in effect_names:
            n = len(EFFECTS[name].parameters)
            effects.append((name, tuple(float(v) for v in x[i : i + n])))
            i += n
        return Candidate(tuple(float(v) for v in x[:n_base]), tuple(effects))

    last: dict[bytes, np.ndarray] = {}

    def fun(z: np.ndarray) -> np.ndarray:
        key = z.tobytes()
        if key not in last:
            last.clear()
            last[key] = np.concatenate(problem.residuals([candidate(z)])[0])
        return last[key]

    def jac(z: np.ndarray) -> np.ndarray:
        f0 = fun(z)
        steps = np.where(z + 1e-3 <= hi, 1e-3, -1e-3)  # forward, backward at an upper bound
        shifted = [z + np.eye(len(z))[j] * steps[j] for j in range(len(z))]
        columns = problem.residuals([candidate(s) for s in shifted])
        return np.column_stack(
            [(np.concatenate(c) - f0) / h for c, h in zip(columns, steps, strict=True)]
        )

    z0 = np.clip(np.array(values) / scale, lo, hi)
    before = problem.evaluations
    sol = least_squares(
        fun, z0, jac=jac, bounds=(lo, hi), method="trf", max_nfev=max_nfev, x_scale=1.0
    )
    best = candidate(sol.x)
    residual = fun(sol.x)
    std, corr = _uncertainty(sol.jac, residual, scale)
    return FitResult(
        candidate=best,
        cost=float(0.5 * residual @ residual),
        samples=len(residual),
        std={p.name: s for p, s in zip(params, std, strict=True)},
        correlation=corr,
        evaluations=problem.evaluations - before,
    )


def _uncertainty(
    jac: np.ndarray, residual: np.ndarray, scale: np.ndarray
) -> tuple[list[float | None], list[list[float]]]:
    """Standard deviations and correlations from the Jacobian (Gauss-Newton covariance)."""
    n, k = jac.shape
    dof = max(n - k, 1)
    s2 = float(residual @ residual) / dof
    try:
        cov = np.linalg.inv(jac.T @ jac) * s2
    except np.linalg.LinAlgError:
        return [None] * k, [[float("nan")] * k for _ in range(k)]
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sd, sd)
    return [float(v) for v in sd * scale], [[float(c) for c in row] for row in corr]
