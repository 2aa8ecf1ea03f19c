"""`vtms-ecu bench recordings`: every measured recording imported and replayed end to end.

Each file of ``../shared/data`` (or ``VTMS_DATA_DIR``) goes through its import preset with the
reference vehicle, into a .blf log with E2E, and through the replay. Figures per preset: files,
hours of log, CPU real-time factor, and two differences of engine-out coolant, model minus
measured (mean and RMS):

- ``coolant_error_*``: the published ``CoolantTempEngineOutModel`` over the rows in ServiceMode
  Normal. The service's observer corrects the model with this very sensor every tick (and the
  supervision re-initialises it at the sensor after 5 s more than 10 K apart above 45 degC), so
  this says how closely the published value follows the sensor, not how good the model is;
- ``open_loop_error_*``: the model alone over the same table, from a uniform start at the
  first coolant reading, each piece between logging gaps on its own (what ``vtms-ecu
  calibrate`` scores). The reference vehicle is a 2.0 l diesel, not these cars: these
  differences show what calibration has to close, they are no target.

With ``--quick`` one file per preset.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from vtms_ecu.benchmarking import Report
from vtms_ecu.canio.dbc import load_database
from vtms_ecu.recordings import read_recording, table_frames, write_log
from vtms_ecu.vehicle import Vehicle, load_vehicle

from .engine import replay

_PRESET_DIRS = {"carobd": "carobd", "kit-seat-leon": "kit_seat_leon"}


def data_dir() -> Path:
    default = Path(__file__).resolve().parents[4] / "shared" / "data"
    return Path(os.environ.get("VTMS_DATA_DIR", default))


def run(quick: bool) -> Report:
    from vtms_ecu.service.core import ServiceCore

    db, vehicle = load_database(), load_vehicle()
    report = Report("recordings")
    root = data_dir()
    report.figures["data_dir"] = str(root)
    with tempfile.TemporaryDirectory() as tmp:
        for preset, folder in _PRESET_DIRS.items():
            files = sorted((root / folder).glob("*.csv"))[: 1 if quick else None]
            log_s = cpu_s = 0.0
            errors: list[np.ndarray] = []
            open_loop: list[np.ndarray] = []
            for path in files:
                log = Path(tmp) / f"{path.stem}.blf"
                table = read_recording(path, preset, vehicle)
                open_loop.extend(_open_loop_errors(table, path.stem, vehicle))
                write_log(log, table_frames(table, db))
                c0 = time.process_time()
                result = replay([log], ServiceCore(db, vehicle))
                cpu_s += time.process_time() - c0
                log_s += result.duration_s
                t = result.table[result.table["ServiceMode"] == 1]
                errors.append(
                    (t["CoolantTempEngineOutModel"] - t["CoolantTempEngineOut"]).to_numpy()
                )
            name = preset.replace("-", "_")
            report.figures[f"{name}_files"] = len(files)
            if not files:
                continue
            err = np.concatenate(errors)
            report.figures[f"{name}_log_hours"] = round(log_s / 3600, 2)
            report.figures[f"{name}_real_time_factor_cpu"] = round(log_s / cpu_s, 1)
            report.figures[f"{name}_coolant_error_mean_K"] = round(float(err.mean()), 2)
            report.figures[f"{name}_coolant_error_rms_K"] = round(
                float(np.sqrt((err**2).mean())), 2
            )
            ol = np.concatenate(open_loop)
            report.figures[f"{name}_open_loop_error_mean_K"] = round(float(ol.mean()), 2)
            report.figures[f"{name}_open_loop_error_rms_K"] = round(
                float(np.sqrt((ol**2).mean())), 2
            )
    return report


def _open_loop_errors(table: Any, name: str, vehicle: Vehicle) -> list[np.ndarray]:
    """Model minus measured engine-out coolant [K], the model run without the observer."""
    from vtms_ecu.calibration import fit as ft
    from vtms_ecu.calibration.data import recording_from_frame, split_at_gaps
    from vtms_ecu.model.network import Model

    model = Model(vehicle.thermal)
    setup = ft.Setup(base=vehicle.thermal, dt_s=vehicle.dt_s)
    out = []
    for piece in split_at_gaps(recording_from_frame(table, name)):
        # Calibration's own prediction (soaked start at the first reading) on the file's model.
        pred = ft.predict(setup, ft.Candidate({}), piece, model)
        err = pred.model_K["coolant_engine_out_degC"] - piece.measured_K["coolant_engine_out_degC"]
        out.append(err[np.isfinite(err)])
    return out
