"""From files to a report: read, split, calibrate, run the effect loop, write everything."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from vtms_ecu.calibration import anchoring
from vtms_ecu.calibration import fit as ft
from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration import report as rp
from vtms_ecu.calibration.channels import PRODUCTION, Exclusion, screen_reference, sensors_for
from vtms_ecu.calibration.consistency import CHANNEL as CONSISTENCY_CHANNEL
from vtms_ecu.calibration.consistency import consistency
from vtms_ecu.calibration.data import CHANNELS, Recording, read_recording, split_at_gaps
from vtms_ecu.calibration.loop import run_loop
from vtms_ecu.calibration.residuals import analyse
from vtms_ecu.calibration.structure import structure_evidence, structure_table
from vtms_ecu.calibration.vehicle_file import read_mapping, solid_cp, write_vehicle
from vtms_ecu.errors import DataError
from vtms_ecu.vehicle import load_vehicle


def hold_out(recs: Sequence[Recording], share: float) -> tuple[list[Recording], list[Recording]]:
    """Without validation data: every recording's last `share` of time is held out.

    Each piece keeps its own start (the held-out part starts from the first coolant reading
    of its window), so a recording's warm-up stays in the calibration part.
    """
    cal, val = [], []
    for r in recs:
        cut = r.duration_s * (1.0 - share)
        cal.append(r.window(0.0, cut, f"{r.name}[:{cut:.0f}s]"))
        val.append(r.window(cut, r.duration_s, f"{r.name}[{cut:.0f}s:]"))
    return cal, val


def calibrate_recordings(
    cal: Sequence[Recording],
    val: Sequence[Recording],
    vehicle_path: Path,
    out_dir: Path,
    channels: Sequence[str] | None = None,
    dt_s: float = 2.0,
    effects: Sequence[str] | None = None,
    rounds: int = 3,
    quick: bool = False,
    progress: Callable[[str], None] | None = None,
    channel_map: Mapping[str, str] | None = None,
    sensor_lag_s: Mapping[str, float] | None = None,
    sensor_noise_K: Mapping[str, float] | None = None,
    structure_from_validation: bool = True,
) -> dict[str, Any]:
    """Calibrate on `cal`, validate on `val`; with `structure_from_validation` the validation
    recordings (held out from the fit) set the calibrated file's structure error, else it keeps
    the source file's (the held-out tail of a calibration recording is no independent route)."""
    vehicle = load_vehicle(vehicle_path)
    if vehicle.effects:
        raise DataError(f"{vehicle_path}: already carries effects; start from the base file")
    data = read_mapping(vehicle_path)
    nodes = {**CHANNELS, **(channel_map or {})}
    # Production channels in every recording (the loop scores on them); a reference channel
    # in every calibration recording (a validation trip on the road has no thermocouples).
    have = [
        c
        for c in nodes
        if all(c in r.measured_K for r in (cal if c not in PRODUCTION else [*cal, *val]))
    ]
    chans = tuple(channels) if channels else tuple(have)
    missing = [c for c in chans if c not in have]
    if missing or not chans:
        raise DataError(f"channel(s) {', '.join(missing) or '-'} not in every recording")
    if not any(c in PRODUCTION for c in chans):
        raise DataError("no production channel (coolant or oil sensor) among the fitted ones")
    # The effect loop scores on the first channel: engine-out coolant when it is there.
    chans = tuple(sorted(chans, key=lambda c: (c not in PRODUCTION, c != CONSISTENCY_CHANNEL)))
    sensors = sensors_for(cal, chans, nodes, sensor_lag_s, sensor_noise_K)
    setup = ft.Setup(
        base=dataclasses.replace(vehicle.thermal, effects=()),
        solid_cp=solid_cp(data),
        dt_s=dt_s,
        channels=chans,
        progress=progress,
        sensors=sensors,
        uncertainty=vehicle.uncertainty,
    )
    # Reference channels are checked before anything is fitted.
    start = ft.Candidate(cp.defaults())
    cal, val, excluded = _screen(setup, cal, val)
    balance = anchoring.energy_balance(
        ft.predict_all(setup, start, cal),
        vehicle.engine.displacement_m3,
        vehicle.engine.fuel_lhv_J_per_kg,
    )
    fuel_ratio = anchoring.fuel_anchor(balance)
    if fuel_ratio is not None:
        setup = dataclasses.replace(setup, prior_center={"heat_input_scale": math.log(fuel_ratio)})
    lr = run_loop(
        setup,
        cal,
        val,
        candidates=effects,
        max_rounds=rounds,
        starts=1 if quick else 2,
        max_nfev=6 if quick else 20,
        candidate_nfev=3 if quick else 10,
        progress=progress,
    )
    fitted = [*ft.joint_names(setup), *(f"{e.name}.{k}" for e in lr.final.effects
                                        for k in e.as_dict())]  # fmt: skip
    final_values = {
        **lr.final.values,
        **{f"{e.name}.{k}": v for e in lr.final.effects for k, v in e.as_dict().items()},
    }
    found = anchoring.findings(final_values, setup.uncertainty, fitted, setup.prior_center)
    out_dir.mkdir(parents=True, exist_ok=True)
    vfile = out_dir / f"{vehicle_path.stem}_calibrated.toml"
    post = lr.final_fit.posterior if lr.final_fit else {}
    post_corr = lr.final_fit.posterior_correlation if lr.final_fit else {}
    source = (
        f"posterior of vtms-ecu calibrate from {vehicle_path.name} on "
        f"{', '.join(r.name for r in cal)}"
    )
    table = anchoring.posterior_uncertainty(
        setup.uncertainty, post, post_corr, source, [f.parameter for f in found]
    )
    header = (
        f"Calibrated from {vehicle_path.name} by vtms-ecu calibrate on "
        f"{', '.join(r.name for r in cal)}.\nSee report.json beside it."
    )
    for f in found:
        header += f"\nSuspect: {f.parameter} = {f.value:.4g}: {f.meaning}."
    source_u = data.get("uncertainty", {})
    if "coolant_heat" in source_u:
        table["coolant_heat"] = dict(source_u["coolant_heat"])
    table["structure"], _ = structure_table(source_u.get("structure"), setup.uncertainty, [], [])
    write_vehicle(vfile, data, lr.final.values, lr.final.effects, header, table)
    posterior = load_vehicle(vfile).uncertainty  # fail here, not in simulate or the daemon
    evidence = (
        structure_evidence(setup, lr.final, val, posterior) if structure_from_validation else []
    )
    table["structure"], whence = structure_table(
        source_u.get("structure"), setup.uncertainty, evidence, [r.name for r in val]
    )
    write_vehicle(vfile, data, lr.final.values, lr.final.effects, header, table)
    load_vehicle(vfile)  # what simulate and the daemon will read: fail here, not there
    # Each recording once (the same file may calibrate and validate); only where the
    # engine-out coolant says where the warm-up ends.
    recs = list({r.name: r for r in [*cal, *val]}.values())
    agree = consistency(setup, lr.final, recs) if chans[0] == CONSISTENCY_CHANNEL else None
    rep, preds = rp.build_report(setup, lr, cal, val, str(vfile), agree)
    rep["sensors"] = {ch: {**s.as_dict(), **(lr.final_fit.weights.get(ch, {}) if lr.final_fit
                                            else {})} for ch, s in sensors.items()}  # fmt: skip
    rep["reference_exclusions"] = [e.as_dict() for e in excluded]
    rep["findings"] = [f.as_dict() for f in found]
    rep["priors"] = {
        n: {"prior_sigma": setup.uncertainty.std(n),
            "prior_source": next(p.source for p in setup.uncertainty.priors if p.name == n),
            "prior_center": setup.prior_center.get(n, 0.0),
            "posterior_sigma": post.get(n),
            "z": round(anchoring.prior_z(n, float(lr.final.values[n]), setup.uncertainty,
                                         setup.prior_center.get(n, 0.0)), 3)}
        for n in ft.joint_names(setup)
    }  # fmt: skip
    rep["energy_balance"] = anchoring.energy_balance(
        preds["final"]["calibration"],
        vehicle.engine.displacement_m3,
        vehicle.engine.fuel_lhv_J_per_kg,
    )
    rep["fuel_anchor"] = fuel_ratio
    rep["posterior_uncertainty"] = table
    rep["structure"] = {
        "evidence": [e.as_dict() for e in evidence],
        "whence": whence,
        "validation_independent": structure_from_validation,
    }
    base_preds = preds["baseline"]["calibration"] + preds["baseline"]["validation"]
    cap = cp.apply(setup.base, lr.baseline.values, setup.solid_cp).capacity_J_per_K
    _, series = analyse(base_preds, chans[0], cap)
    rp.write_all(out_dir, rep, preds, series)
    return rep


def _screen(
    setup: ft.Setup, cal: Sequence[Recording], val: Sequence[Recording]
) -> tuple[list[Recording], list[Recording], list[Exclusion]]:
    """Calibration and validation recordings with their bad reference samples excluded."""
    cal_ok, ex_cal = screen_reference(cal, setup.sensors)
    val_ok, ex_val = screen_reference(val, setup.sensors)
    # A file that calibrates and validates is listed once.
    return cal_ok, val_ok, list(dict.fromkeys([*ex_cal, *ex_val]))


def calibrate_files(
    data: Sequence[Path],
    validate: Sequence[Path],
    vehicle_path: Path,
    out_dir: Path,
    channels: Sequence[str] | None = None,
    preset: str | None = None,
    dt_s: float = 2.0,
    holdout: float = 0.3,
    effects: Sequence[str] | None = None,
    rounds: int = 3,
    quick: bool = False,
    progress: Callable[[str], None] | None = None,
    inputs: str | Path | None = None,
    channel_map: Mapping[str, str] | None = None,
    sensor_lag_s: Mapping[str, float] | None = None,
    sensor_noise_K: Mapping[str, float] | None = None,
) -> dict[str, Any]:
    vehicle = load_vehicle(vehicle_path)

    def read(paths: Sequence[Path]) -> list[Recording]:
        return [
            piece
            for p in paths
            for piece in split_at_gaps(read_recording(p, preset, vehicle, inputs, channel_map))
        ]

    cal = read(data)
    if validate:
        val = read(validate)
    else:
        cal, val = hold_out(cal, holdout)
    return calibrate_recordings(
        cal, val, vehicle_path, out_dir, channels, dt_s, effects, rounds, quick, progress,
        channel_map, sensor_lag_s, sensor_noise_K, structure_from_validation=bool(validate),
    )  # fmt: skip
