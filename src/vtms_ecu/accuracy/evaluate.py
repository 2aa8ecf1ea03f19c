"""One table -> imported as ``vtms-ecu import --preset generic`` does, replayed through the
service core as the daemon runs it, every published temperature scored against its reference
channel and, when a truth file accompanies the table, against the truth."""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from vtms_ecu.canio.faults import ServiceMode
from vtms_ecu.errors import DataError
from vtms_ecu.recordings import GENERIC_COLUMNS, read_recording, table_frames
from vtms_ecu.replay import replay_frames
from vtms_ecu.service.core import ServiceCore

from .checks import MAX_LAG_S, MAX_LAG_TRUTH_S, Context, Flag, check_reference, lag_s
from .scoring import at_ticks, phases, qualifier_shares, score

_log = logging.getLogger(__name__)

#: The published virtual temperatures (DBC signal names).
OUTPUTS = ("ValveBridgeTemp", "StagnantCoolantTemp", "CoolantTempEngineOutModel", "OilTempModel")
#: Reference column -> output it scores, fixed; ``--channel-map`` adds or overrides.
REFERENCE_MAP: dict[str, str] = {
    "valve_bridge_degC": "ValveBridgeTemp",
    "head_jacket_coolant_degC": "StagnantCoolantTemp",
    "oil_temp_degC": "OilTempModel",
}
#: Truth column of each output (the plant's truth tables, ``vtms_ecu.sim``).
TRUTH_COLUMNS: dict[str, str] = {
    "ValveBridgeTemp": "valve_bridge_degC",
    "StagnantCoolantTemp": "head_jacket_coolant_degC",
    "CoolantTempEngineOutModel": "coolant_engine_out_degC",
    "OilTempModel": "oil_temp_degC",
}
TRUTH_SUFFIX = ".truth.csv"


@dataclass
class Series:
    """What a plot of one output needs (not written to JSON)."""

    output: str
    time_s: np.ndarray
    published: np.ndarray
    sigma: np.ndarray | None
    reference: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)
    truth: np.ndarray | None = None  # at the tick times
    qualifier: np.ndarray | None = None  # published qualifier per tick (None: not published)


@dataclass
class RouteResult:
    name: str
    table: str
    truth: str | None
    summary: dict[str, object]
    series: list[Series]


def truth_path_for(table: Path) -> Path | None:
    p = table.with_name(table.name.removesuffix(".csv") + TRUTH_SUFFIX)
    return p if p.is_file() and p != table else None


def _time_offset(path: Path) -> float:
    """read_recording shifts time to start at its first complete row; the truth follows."""
    raw = pd.read_csv(path)
    by_norm = {str(c).strip().lower(): c for c in raw.columns}
    cols = [by_norm[c.lower()] for c in GENERIC_COLUMNS if c.lower() in by_norm]
    numeric = raw[cols].apply(pd.to_numeric, errors="coerce")
    complete = numeric.notna().all(axis=1)
    times = numeric.loc[complete, by_norm["time_s"]] if "time_s" in by_norm else None
    return float(times.min()) if times is not None and len(times) else 0.0


def evaluate_table(
    path: str | Path,
    core: ServiceCore,
    channel_map: Mapping[str, str] | None = None,
) -> RouteResult | None:
    """Score one table; None (logged) when it has neither a reference channel nor a truth."""
    p = Path(path)
    mapping = {**REFERENCE_MAP, **(channel_map or {})}
    df = read_recording(p, "generic")
    refs = {c: o for c, o in mapping.items() if c in df.columns}
    truth_p = truth_path_for(p)
    truth = None
    if truth_p is not None:
        truth = pd.read_csv(truth_p)
        if "time_s" not in truth.columns:
            raise DataError(f"{truth_p}: no time_s column")
        truth = truth.assign(time_s=truth["time_s"] - _time_offset(p))
    if not refs and truth is None:
        _log.warning("%s: no reference channel (%s) and no truth: skipped", p, ", ".join(mapping))
        return None
    result = replay_frames(table_frames(df, core.db), core)
    ticks = result.table
    tick_t = ticks["time_s"].to_numpy(float)
    coolant = ticks["CoolantTempEngineOut"].to_numpy(float)
    if not np.isfinite(coolant).any():
        coolant = ticks["CoolantTempEngineOutModel"].to_numpy(float)
    opening_degC = core.vehicle.thermal.thermostat.heating_temps_K[0] - 273.15
    masks = phases(tick_t, ticks["EngineRunning"].to_numpy(float), coolant, opening_degC)
    ctx = Context(
        df["time_s"].to_numpy(float),
        df["engine_speed_rpm"].to_numpy(float),
        df["bmep_bar"].to_numpy(float),
        df["engine_running"].to_numpy(float),
        df["coolant_engine_out_degC"].to_numpy(float)
        if "coolant_engine_out_degC" in df.columns
        else None,
    )
    init = ticks["ServiceMode"].to_numpy(int) == int(ServiceMode.INIT)
    flags: list[Flag] = []
    scores: list[dict[str, object]] = []
    series: list[Series] = []
    shares: dict[str, object] = {}
    lags: dict[str, object] = {}
    for output in OUTPUTS:
        published = ticks[output].to_numpy(float)
        sig_col, q_col = f"{output}Sigma", f"{output}Qual"
        sigma = ticks[sig_col].to_numpy(float) if sig_col in ticks.columns else None
        qual = ticks[q_col].to_numpy(float) if q_col in ticks.columns else None
        shares[output] = qualifier_shares(qual)
        if qual is None:  # an output without a qualifier is not a value before the model runs
            published = np.where(init, np.nan, published)
        s = Series(output, tick_t, published, sigma, qualifier=qual)
        for column in [c for c, o in refs.items() if o == output]:
            values = df[column].to_numpy(float)
            usable, col_flags = check_reference(column, values, ctx)
            lag, leader, limit = _lag(column, output, values, usable, ctx, truth)
            lags[column] = {"lag_s": lag, "against": leader, "limit_s": limit}
            if lag is not None and lag > limit:
                col_flags.append(
                    Flag(column, "lag", int(usable.sum()), float(ctx.time_s[0]),
                         float(ctx.time_s[-1]), f"{lag:.0f} s behind {leader}"),
                )  # fmt: skip
                usable = np.zeros_like(usable)
            flags += col_flags
            ref = at_ticks(ctx.time_s, values, usable, tick_t)
            s.reference[column] = (ctx.time_s, values, usable)
            scores.append(_entry(output, "reference", column, published - ref, sigma, qual, masks))
        tcol = TRUTH_COLUMNS.get(output)
        if truth is not None and tcol in truth.columns:
            t_true = np.interp(tick_t, truth["time_s"], truth[tcol].to_numpy(float))
            s.truth = t_true
            scores.append(_entry(output, "truth", tcol, published - t_true, sigma, qual, masks))
        series.append(s)
    summary = {
        "table": str(p),
        "truth": str(truth_p) if truth_p else None,
        "duration_s": float(result.duration_s),
        "ticks": len(ticks),
        "phase_ticks": {k: int(v.sum()) for k, v in masks.items()},
        "qualifier_share": shares,
        "sigma_available": {o: f"{o}Sigma" in ticks.columns for o in OUTPUTS},
        "flags": [asdict(f) for f in flags],
        "reference_lag": lags,
        "scores": scores,
    }
    return RouteResult(p.stem, str(p), summary["truth"], summary, series)  # type: ignore[arg-type]


def _lag(
    column: str,
    output: str,
    values: np.ndarray,
    usable: np.ndarray,
    ctx: Context,
    truth: pd.DataFrame | None,
) -> tuple[float | None, str | None, float]:
    """The channel's lag behind the truth, else behind the production coolant sensor (see
    :mod:`.checks`); (None, None, limit) where no independent leader exists."""
    y = np.where(usable, values, np.nan)
    tcol = column if truth is not None and column in truth.columns else None
    if truth is not None and tcol is None and TRUTH_COLUMNS.get(output) in truth.columns:
        tcol = TRUTH_COLUMNS[output]
    if truth is not None and tcol is not None:
        lead = np.interp(ctx.time_s, truth["time_s"], truth[tcol].to_numpy(float))
        return lag_s(ctx.time_s, y, lead), f"truth {tcol}", MAX_LAG_TRUTH_S
    if (
        ctx.coolant_degC is not None
        and output != "OilTempModel"
        and column != "coolant_engine_out_degC"
    ):
        return lag_s(ctx.time_s, y, ctx.coolant_degC), "coolant_engine_out_degC", MAX_LAG_S
    return None, None, MAX_LAG_S


def _entry(
    output: str,
    against: str,
    column: str,
    err: np.ndarray,
    sigma: np.ndarray | None,
    qual: np.ndarray | None,
    masks: dict[str, np.ndarray],
) -> dict[str, object]:
    return {"output": output, "against": against, "column": column} | score(err, sigma, qual, masks)
