"""Do the recordings agree? The warm-up heat each one asks for, fitted on its own.

One parameter set serves every recording of a calibration. When the recordings differ in
something the logs do not carry (a cabin heater at full demand on some trips, an A/C's
reheat, a low coolant level), no parameter set fits them all, and the validation error has a
floor no effect of the logged inputs can lower. This check measures that floor.

For each recording, the heat-input scale alone is refitted on its warm-up (the thesis's
first stage: before the thermostat opens the coolant's rise is the heat balance of the
engine's masses), every other parameter and effect held at the calibrated model's values.
Its 1-sigma counts the residual's correlation time: a warm-up that is off for two minutes
is off once, not twelve times. Of three or more cold starts, one stands out when its scale
lies more than MIN_DEVIATION of the median and Z_LIMIT sigma from the median of all; of two,
neither can be named, but they disagree by the same test on their difference. Recordings
without a warm-up (warm restarts, pieces after a logging gap, held-out tails) are listed
without a verdict. Each recording's RMSE, max and time to 80 degC with its own scale say
what the model reaches on it once its heat is known.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vtms_ecu.calibration import fit as ft
from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration.data import Recording
from vtms_ecu.calibration.loop import CORRELATION_TIME_S
from vtms_ecu.calibration.residuals import acf_sum
from vtms_ecu.model.linalg import FloatArray

PARAMETER = "heat_input_scale"
STAGE = "warmup"
MAX_NFEV = 8
# A recording stands out when its scale lies Z_LIMIT sigma and MIN_DEVIATION (relative) from
# the median of all. The sigma counts noise only, not the model's structure: on the reference
# plant with its true parameters, identical NEDC warm-ups at 5 degC agree to 0.05 % while a
# WLTC at 15 degC asks for 4.5 % less heat (the plant's hose and sensor, which the model
# lacks, weigh differently on another cycle), 5 sigma apart. Below MIN_DEVIATION the heat
# maps' own accuracy between operating regions is the limit, whatever the statistics say.
Z_LIMIT = 3.0
MIN_DEVIATION = 0.1
CHANNEL = "coolant_engine_out_degC"  # the warm-up is where this channel says it is


def correlation_samples(e: FloatArray, floor: float = 1.0) -> float:
    """Samples per independent one in a residual: twice its autocorrelation's integral up
    to the first zero crossing less one, at least `floor`. On a short record the estimate
    runs low (the mean taken out, the first zero comes early): callers give a floor."""
    e = np.asarray(e, dtype=np.float64)
    e = e[np.isfinite(e)]
    if e.size < 3:
        return floor
    return max(2.0 * acf_sum(e - float(np.mean(e))) - 1.0, floor, 1.0)


@dataclass(frozen=True)
class RecordingHeat:
    """One recording's own warm-up heat, relative to the calibrated model's."""

    recording: str
    scale: float | None  # own heat-input scale / the calibrated one; None: no warm-up in it
    sigma: float | None  # 1-sigma of `scale`, the residual's correlation counted
    rmse_K: float  # whole recording, calibrated model
    max_abs_K: float
    own_rmse_K: float  # whole recording, with its own scale
    own_max_abs_K: float
    warm_up_error_s: float | None = None  # model - measured time to 80 degC, calibrated
    own_warm_up_error_s: float | None = None  # the same with its own scale
    at_bound: bool = False  # the own scale ended at its parameter's bound
    stands_out: bool | None = None  # None: not judged (no warm-up, or one of two)

    def as_dict(self) -> dict[str, Any]:
        """The figures as JSON takes them: what could not be measured is None, never NaN."""
        out = dataclasses.asdict(self)
        return {k: None if isinstance(v, float) and not math.isfinite(v) else v
                for k, v in out.items()}  # fmt: skip


def _errors(p: ft.Prediction, channel: str) -> tuple[float, float, float | None]:
    """RMSE, max |error| and the error of the time to 80 degC (None: no such time)."""
    m = ft.metrics([p], [channel]).get(channel, {})
    timed = ft.warm_up_times([p], channel)
    late = timed[0]["error_s"] if timed else None
    return m.get("rmse_K", math.nan), m.get("max_abs_K", math.nan), late


def recording_heat(
    setup: ft.Setup, cand: ft.Candidate, rec: Recording, channel: str
) -> RecordingHeat:
    """Refit the heat-input scale on one recording's warm-up, the rest as `cand` has it."""
    rmse, mx, late = _errors(ft.predict(setup, cand, rec), channel)
    common = float(cand.values.get(PARAMETER, 1.0))
    r = ft.fit(setup, [rec], STAGE, [PARAMETER], cand.values, cand.effects, max_nfev=MAX_NFEV)
    if not r.fitted or r.fun is None or r.jac is None:
        return RecordingHeat(rec.name, None, None, rmse, mx, rmse, mx, late, late)
    own = float(r.values[PARAMETER])
    own_pred = ft.predict(setup, ft.Candidate(r.values, cand.effects), rec)
    # The correlation time of the channel's residual on the fit's grid over the warm-up, at
    # least the loop's (a minute): a smooth warm-up residual is one bump, not many samples.
    tau = 1.0
    for _, grid, masks, meas in ft.make_plan(setup, [rec], STAGE):
        if channel in masks:
            e = np.interp(grid, rec.trace.time_s, own_pred.model_K[channel]) - meas[channel]
            tau = correlation_samples(e[masks[channel]], CORRELATION_TIME_S / setup.spacing_s)
    sigma = r.uncertainty.get(PARAMETER, math.nan) * math.sqrt(tau)
    own_rmse, own_mx, own_late = _errors(own_pred, channel)
    return RecordingHeat(
        rec.name, own / common, sigma / common, rmse, mx, own_rmse, own_mx, late, own_late,
        bool(cp.at_bound({PARAMETER: own})),
    )  # fmt: skip


def consistency(
    setup: ft.Setup, cand: ft.Candidate, recs: Sequence[Recording], channel: str = CHANNEL
) -> dict[str, Any]:
    """Every recording's own warm-up heat and whether they scatter beyond their noise."""
    rows = [recording_heat(setup, cand, r, channel) for r in recs]
    if setup.progress:
        setup.progress(f"consistency: {len(rows)} recordings refitted")
    return summarise(rows)


def summarise(rows: Sequence[RecordingHeat]) -> dict[str, Any]:
    """The median of the scales, who stands out from it, and the scatter in sigma.

    `chi2_reduced` is the scatter about the weighted mean in units of the sigmas: noise
    alone gives about one, different drive cycles on a correct model already far more (the
    sigma leaves out the model's structure), so it is a figure, not the test.
    """
    ok = [r for r in rows if r.scale is not None and r.sigma is not None and r.sigma > 0.0]
    out: dict[str, Any] = {
        "parameter": PARAMETER,
        "stage": STAGE,
        "judged": len(ok),
        "min_deviation": MIN_DEVIATION,
        "z_limit": Z_LIMIT,
        "median": None,
        "chi2_reduced": None,
        "disagree": False,
        "recordings": [r.as_dict() for r in rows],
    }
    if len(ok) < 2:
        return out
    s = np.array([r.scale for r in ok], dtype=np.float64)
    sig = np.array([r.sigma for r in ok], dtype=np.float64)
    median = float(np.median(s))
    w = 1.0 / sig**2
    mean = float(np.sum(w * s) / np.sum(w))
    chi2 = float(np.sum(w * (s - mean) ** 2)) / (len(ok) - 1)
    if len(ok) == 2:
        diff = abs(float(s[1] - s[0]))
        disagree = diff > MIN_DEVIATION * median and diff > Z_LIMIT * math.hypot(*sig)
        flags: dict[str, bool | None] = {r.recording: None for r in ok}
    else:
        dev = np.abs(s - median)
        far = (dev > MIN_DEVIATION * median) & (dev > Z_LIMIT * sig)
        flags = {r.recording: bool(f) for r, f in zip(ok, far, strict=True)}
        disagree = bool(far.any())
    marked = [dataclasses.replace(r, stands_out=flags.get(r.recording)) for r in rows]
    out.update(
        median=median,
        chi2_reduced=chi2,
        disagree=bool(disagree),
        recordings=[r.as_dict() for r in marked],
    )
    return out
