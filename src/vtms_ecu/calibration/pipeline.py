"""From files to a report: read, split, calibrate, run the effect loop, write everything."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from vtms_ecu.calibration import fit as ft
from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration import report as rp
from vtms_ecu.calibration.consistency import CHANNEL as CONSISTENCY_CHANNEL
from vtms_ecu.calibration.consistency import consistency
from vtms_ecu.calibration.data import CHANNELS, Recording, read_recording, split_at_gaps
from vtms_ecu.calibration.loop import run_loop
from vtms_ecu.calibration.residuals import analyse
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
) -> dict[str, Any]:
    vehicle = load_vehicle(vehicle_path)
    if vehicle.effects:
        raise DataError(f"{vehicle_path}: already carries effects; start from the base file")
    data = read_mapping(vehicle_path)
    have = [c for c in CHANNELS if all(c in r.measured_K for r in [*cal, *val])]
    chans = tuple(channels) if channels else tuple(have)
    missing = [c for c in chans if c not in have]
    if missing or not chans:
        raise DataError(f"channel(s) {', '.join(missing) or '-'} not in every recording")
    # The effect loop scores on the first channel: engine-out coolant when it is there.
    chans = tuple(sorted(chans, key=lambda c: c != "coolant_engine_out_degC"))
    setup = ft.Setup(
        base=dataclasses.replace(vehicle.thermal, effects=()),
        solid_cp=solid_cp(data),
        dt_s=dt_s,
        channels=chans,
        progress=progress,
    )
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
    out_dir.mkdir(parents=True, exist_ok=True)
    vfile = out_dir / f"{vehicle_path.stem}_calibrated.toml"
    write_vehicle(
        vfile,
        data,
        lr.final.values,
        lr.final.effects,
        f"Calibrated from {vehicle_path.name} by vtms-ecu calibrate on "
        f"{', '.join(r.name for r in cal)}.\nSee report.json beside it.",
    )
    load_vehicle(vfile)  # what simulate and the daemon will read: fail here, not there
    # Each recording once (the same file may calibrate and validate); only where the
    # engine-out coolant says where the warm-up ends.
    recs = list({r.name: r for r in [*cal, *val]}.values())
    agree = consistency(setup, lr.final, recs) if chans[0] == CONSISTENCY_CHANNEL else None
    rep, preds = rp.build_report(setup, lr, cal, val, str(vfile), agree)
    base_preds = preds["baseline"]["calibration"] + preds["baseline"]["validation"]
    cap = cp.apply(setup.base, lr.baseline.values, setup.solid_cp).capacity_J_per_K
    _, series = analyse(base_preds, chans[0], cap)
    rp.write_all(out_dir, rep, preds, series)
    return rep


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
) -> dict[str, Any]:
    vehicle = load_vehicle(vehicle_path)

    def read(paths: Sequence[Path]) -> list[Recording]:
        return [
            piece
            for p in paths
            for piece in split_at_gaps(read_recording(p, preset, vehicle, inputs))
        ]

    cal = read(data)
    if validate:
        val = read(validate)
    else:
        cal, val = hold_out(cal, holdout)
    return calibrate_recordings(
        cal, val, vehicle_path, out_dir, channels, dt_s, effects, rounds, quick, progress
    )
