"""Fit of the vehicle file's model-structure terms (``[uncertainty.structure.<output>]``,
docs/sigma.md) against tables with a truth, e.g. the independent test plant's.

Each table is replayed once through a ServiceCore whose sigma limits are infinite, which
records per published tick what the sigma is built from (model/output_sigma.py): the
observer's variance at the output's node (P + W W'), the node's lead over the engine-out
coolant, its mean rate, the mean-square innovation, the fallback margin, and the qualifier of
the mode before the sigma rule. A grid of terms then only re-combines these arrays:

    sigma^2 = var + margin^2 + std_K^2 + (lead_fraction * lead)^2 + (lag_s * rate)^2
            + innovation_fraction^2 * ms_innovation

and the qualifier is the mode's, Degraded where a Valid one's sigma exceeds its limit. The
sigma's one other use, the 3-sigma physical bound (supervision/arbitration.py), stays as it
was with the file's terms when recorded: re-measure the result with ``vtms-ecu accuracy``,
which runs it. Per output the fit keeps the grid point with the most Valid ticks
for which every table meets the :class:`Criteria`; ties go to the narrower median band.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from cantools.database import Database

from vtms_ecu.canio.faults import Qualifier
from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.observer import Observer
from vtms_ecu.model.output_sigma import OutputSigma
from vtms_ecu.model.params import ENGINE_OUTLET
from vtms_ecu.model.uncertainty import OUTPUT_NODES, OUTPUTS, Uncertainty
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.vehicle import Vehicle

from .evaluate import evaluate_table

__all__ = [
    "DEFAULT_GRID",
    "RECORD_SUFFIX",
    "SIGNALS",
    "Criteria",
    "Grid",
    "OutputFit",
    "RouteRecord",
    "RouteScore",
    "Terms",
    "combine",
    "fit_output",
    "fit_structure",
    "record_table",
    "score_route",
    "structure_toml",
]

#: DBC signal of each output, model/uncertainty.OUTPUTS order.
SIGNALS = ("StagnantCoolantTemp", "ValveBridgeTemp", "CoolantTempEngineOutModel", "OilTempModel")
#: File suffix of a saved :class:`RouteRecord`.
RECORD_SUFFIX = ".sigma_parts.npz"
_VALID, _DEGRADED = int(Qualifier.VALID), int(Qualifier.DEGRADED)


@dataclass(frozen=True)
class Terms:
    """The structure terms of one output (the vehicle file's keys but lead_of and source)."""

    std_K: float = 0.0
    lead_fraction: float = 0.0
    lag_s: float = 0.0
    innovation_fraction: float = 0.0


@dataclass(frozen=True)
class Grid:
    """Candidate values of each term; the fit tries every combination."""

    std_K: tuple[float, ...]
    lead_fraction: tuple[float, ...]
    lag_s: tuple[float, ...]
    innovation_fraction: tuple[float, ...]

    def points(self) -> Iterable[Terms]:
        for p in itertools.product(
            self.std_K, self.lead_fraction, self.lag_s, self.innovation_fraction
        ):
            yield Terms(*p)


#: The grid of the reference vehicle's fit (docs/sigma.md).
DEFAULT_GRID = Grid(
    std_K=(0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 5.0, 6.0, 8.0),
    lead_fraction=(0.0, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.2, 0.25, 0.3),
    lag_s=(0.0, 5.0, 10.0, 20.0, 40.0),
    innovation_fraction=(0.0, 1.0, 2.0, 3.0, 4.0, 5.0),
)


@dataclass(frozen=True)
class Criteria:
    """What every table must meet: truth within 2 sigma on at least ``within_2sigma`` of the
    ticks with qualifier 0 or 1, at most ``valid_beyond_3sigma`` of the Valid ticks beyond 3
    sigma."""

    within_2sigma: float = 0.93
    valid_beyond_3sigma: float = 0.005


@dataclass(frozen=True)
class RouteRecord:
    """One table's published ticks, (ticks, 4) arrays in OUTPUTS order but ``innovation``."""

    name: str
    error_K: FloatArray  # published - truth (NaN: not scored)
    base_qualifier: np.ndarray  # the mode's qualifier, before the sigma rule
    variance_K2: FloatArray  # the observer's P + W W' at the node (NaN: no model)
    lead_K: FloatArray  # the node of the output's lead_of minus the engine-out node
    rate_K_per_s: FloatArray  # the node's mean rate (model/output_sigma.RATE_TIME_S)
    innovation_ms_K2: FloatArray  # (ticks,) the observer's mean-square innovation
    margin_K: FloatArray  # (ticks,) the fallback margin of the valve bridge (0 elsewhere)

    def save(self, path: Path) -> None:
        np.savez_compressed(path, **{f.name: getattr(self, f.name) for f in _FIELDS})

    @classmethod
    def load(cls, path: Path) -> RouteRecord:
        with np.load(path) as z:
            return cls(
                **{f.name: (str(z[f.name]) if f.name == "name" else z[f.name]) for f in _FIELDS}
            )


_FIELDS = dataclasses.fields(RouteRecord)


class _RecordingSigma(OutputSigma):
    """OutputSigma that keeps, from its latest call, what the sigma was built from."""

    def __init__(self, vehicle: Vehicle) -> None:
        super().__init__(vehicle.uncertainty)
        by_name = {s.output: s for s in vehicle.uncertainty.structure}
        node_of = dict(zip(OUTPUTS, OUTPUT_NODES, strict=True))
        self._lead_nodes = [node_of[by_name[name].lead_output] for name in OUTPUTS]
        self.latest: list[float] = [math.nan] * (3 * len(OUTPUTS) + 1)

    def sigmas_K(self, observer: Observer, temps_K: FloatArray, dt_s: float) -> list[float]:
        sigma = super().sigmas_K(observer, temps_K, dt_s)
        temps = temps_K.tolist()
        out = temps[ENGINE_OUTLET]
        self.latest = [
            *observer.variance(list(OUTPUT_NODES)).tolist(),
            *(temps[n] - out for n in self._lead_nodes),
            *self.rate_K_per_s,
            observer.innovation_ms_K2,
        ]
        return sigma


class _RecordingCore(ServiceCore):
    """The service core, recording the sigma's parts at every tick that publishes."""

    def __init__(self, db: Database, vehicle: Vehicle, **kwargs: Any) -> None:
        super().__init__(db, vehicle, **kwargs)
        self._recorder = _RecordingSigma(vehicle)
        self._output_sigma = self._recorder
        self.rows: list[list[float]] = []

    def tick(self, t_ns: int, lag_ns: int = 0, deadline_missed: bool = False) -> list[Any]:
        frames = super().tick(t_ns, lag_ns, deadline_missed)
        if frames:
            parts = self._recorder.latest if self.output_sigma is not None else None
            margin = self._verdict.valve_bridge_margin_K if self._verdict is not None else 0.0
            self.rows.append([*(parts or [math.nan] * len(self._recorder.latest)), margin])
        return frames


def record_table(
    table: str | Path, db: Database, vehicle: Vehicle, **core_kwargs: Any
) -> RouteRecord:
    """Replay ``table`` (with its ``.truth.csv``) once and record the sigma's parts per tick
    (``core_kwargs``: ServiceCore's, e.g. ``dt_s`` and ``inputs``)."""
    limits = dict.fromkeys(vehicle.uncertainty.limits_K, math.inf)
    free = dataclasses.replace(
        vehicle, uncertainty=dataclasses.replace(vehicle.uncertainty, limits_K=limits)
    )
    core = _RecordingCore(db, free, **core_kwargs)
    result = evaluate_table(table, core)
    if result is None or any(s.truth is None for s in result.series):
        raise ValueError(f"{table}: no truth file beside the table")
    series = {s.output: s for s in result.series}
    rows = np.asarray(core.rows, float)
    n = len(OUTPUTS)
    if len(rows) != len(series[SIGNALS[0]].published):
        raise RuntimeError(
            f"{table}: {len(rows)} recorded ticks, {len(series[SIGNALS[0]].published)} published"
        )
    err = np.column_stack([series[s].published - series[s].truth for s in SIGNALS])  # type: ignore[operator]
    qual = np.column_stack([series[s].qualifier for s in SIGNALS]).astype(np.int64)  # type: ignore[arg-type]
    return RouteRecord(
        Path(table).stem,
        err,
        qual,
        rows[:, 0:n],
        rows[:, n : 2 * n],
        rows[:, 2 * n : 3 * n],
        rows[:, 3 * n],
        rows[:, 3 * n + 1],
    )


def _variance(record: RouteRecord, index: int, terms: Terms) -> FloatArray:
    var = (
        record.variance_K2[:, index]
        + terms.std_K**2
        + (terms.lead_fraction * record.lead_K[:, index]) ** 2
        + (terms.lag_s * record.rate_K_per_s[:, index]) ** 2
        + terms.innovation_fraction**2 * record.innovation_ms_K2
    )
    if SIGNALS[index] == "ValveBridgeTemp":
        var = var + record.margin_K**2
    return var


def combine(record: RouteRecord, index: int, terms: Terms) -> FloatArray:
    """The 1-sigma of output ``index`` on every tick of ``record`` with these terms."""
    return np.sqrt(_variance(record, index, terms))


@dataclass(frozen=True)
class RouteScore:
    """One output on one table with one set of terms."""

    within_2sigma: float  # share of the ticks with qualifier 0/1 (NaN: none)
    valid_beyond_3sigma: float  # share of the Valid ticks (0: none)
    valid: int  # Valid ticks
    median_band_K: float  # median 2-sigma of the ticks with qualifier 0/1

    def meets(self, criteria: Criteria) -> bool:
        return (
            not self.within_2sigma < criteria.within_2sigma
            and self.valid_beyond_3sigma <= criteria.valid_beyond_3sigma
        )


def _scored(record: RouteRecord, index: int) -> RouteRecord:
    """The ticks of one output the criteria judge: a finite error, qualifier 0 or 1."""
    keep = np.isfinite(record.error_K[:, index]) & (record.base_qualifier[:, index] <= _DEGRADED)
    return RouteRecord(
        record.name,
        *(getattr(record, f.name)[keep] for f in _FIELDS[1:]),  # type: ignore[arg-type]
    )


def score_route(record: RouteRecord, index: int, terms: Terms, limit_K: float) -> RouteScore:
    """Qualifiers and coverage of output ``index`` as the service would publish them: the
    mode's qualifier, Degraded where a Valid one's sigma is above ``limit_K``."""
    return _score(_scored(record, index), index, terms, limit_K)


def _score(scored: RouteRecord, index: int, terms: Terms, limit_K: float) -> RouteScore:
    var = _variance(scored, index, terms)  # squares throughout: no root per tick
    err2 = scored.error_K[:, index] ** 2
    valid = (scored.base_qualifier[:, index] == _VALID) & (var <= limit_K * limit_K)
    n, n_valid = len(var), int(valid.sum())
    if n == 0:
        return RouteScore(math.nan, 0.0, 0, math.nan)
    within = float(np.count_nonzero(err2 <= 4.0 * var)) / n
    beyond = float(np.count_nonzero(err2[valid] > 9.0 * var[valid])) / n_valid if n_valid else 0.0
    return RouteScore(within, beyond, n_valid, 2.0 * math.sqrt(float(np.median(var))))


@dataclass(frozen=True)
class OutputFit:
    """The terms chosen for one output (None: no grid point meets the criteria), with their
    score on each table."""

    output: str
    terms: Terms | None
    scores: dict[str, RouteScore]
    candidates: int  # grid points that meet the criteria

    def as_dict(self) -> dict[str, object]:
        return {
            "output": self.output,
            "terms": None if self.terms is None else dataclasses.asdict(self.terms),
            "candidates": self.candidates,
            "scores": {k: dataclasses.asdict(v) for k, v in self.scores.items()},
        }


def fit_output(
    records: Sequence[RouteRecord],
    index: int,
    limit_K: float,
    grid: Grid = DEFAULT_GRID,
    criteria: Criteria = Criteria(),
) -> OutputFit:
    """The grid point with the most Valid ticks over ``records`` that meets ``criteria`` on
    every record; ties: the narrowest mean of the median bands, then the grid's order."""
    best: tuple[int, float] | None = None
    chosen: tuple[Terms, dict[str, RouteScore]] | None = None
    candidates = 0
    scored = [_scored(r, index) for r in records]
    for terms in grid.points():
        scores = {r.name: _score(r, index, terms, limit_K) for r in scored}
        if not all(s.meets(criteria) for s in scores.values()):
            continue
        candidates += 1
        key = (
            -sum(s.valid for s in scores.values()),
            float(np.nanmean([s.median_band_K for s in scores.values()])),
        )
        if best is None or key < best:
            best, chosen = key, (terms, scores)
    if chosen is None:
        return OutputFit(OUTPUTS[index], None, {}, 0)
    return OutputFit(OUTPUTS[index], chosen[0], chosen[1], candidates)


def fit_structure(
    records: Sequence[RouteRecord],
    limits_K: dict[str, float],
    grid: Grid = DEFAULT_GRID,
    criteria: Criteria = Criteria(),
) -> list[OutputFit]:
    """:func:`fit_output` for every output (OUTPUTS order)."""
    return [
        fit_output(records, i, limits_K[name], grid, criteria) for i, name in enumerate(OUTPUTS)
    ]


def structure_toml(fits: Sequence[OutputFit], uncertainty: Uncertainty) -> list[str]:
    """The fitted terms as the vehicle file's ``[uncertainty.structure.<output>]`` tables
    (lead_of and source as in ``uncertainty``; an output without a fit says so)."""
    by_name = {s.output: s for s in uncertainty.structure}
    lines: list[str] = []
    for fit in fits:
        old = by_name[fit.output]
        lines.append(f"[uncertainty.structure.{fit.output}]")
        if fit.terms is None:
            lines += ["# no grid point meets the criteria on every table", ""]
            continue
        t = fit.terms
        lines.append(f"std_K = {t.std_K!r}")
        lines.append(f"lead_fraction = {t.lead_fraction!r}")
        if old.lead_output != fit.output:
            lines.append(f'lead_of = "{old.lead_output}"')
        if t.lag_s:
            lines.append(f"lag_s = {t.lag_s!r}")
        lines.append(f"innovation_fraction = {t.innovation_fraction!r}")
        lines += [f'source = "{old.source}"', ""]
    return lines
