"""CAN logs as calibration recordings: the DBC input messages decoded into generic columns.

Frames are read by `vtms_ecu.recordings.read_frames` (any python-can log format) and decoded
by the product's own `InputDecoder` (E2E checked: a frame with a bad counter or CRC is not
used). Each signal is sampled at 1 Hz by holding its last usable value.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vtms_ecu.calibration.data import Recording, recording_from_frame
from vtms_ecu.errors import DataError

# DBC signal -> generic column (units as in the DBC: rpm, bar, km/h, degC, %).
SIGNALS = {
    "EngineSpeed": "engine_speed_rpm",
    "BMEP": "bmep_bar",
    "EngineRunning": "engine_running",
    "VehicleSpeed": "vehicle_speed_kmh",
    "AmbientTemp": "ambient_temp_degC",
    "CoolantTempEngineOut": "coolant_engine_out_degC",
    "CoolantPumpDuty": "coolant_pump_duty_pct",
    "FanDuty": "fan_duty_pct",
}
SAMPLE_S = 1.0


def is_can_log(path: Path) -> bool:
    from vtms_ecu.recordings.logformats import log_format

    if path.suffix.lower() == ".csv":
        return False  # tables first: python-can's CSV logs carry a fixed header, checked below
    try:
        log_format(path)
    except DataError:
        return False
    return True


def read_can_log(paths: Sequence[Path], name: str | None = None) -> Recording:
    import pandas as pd

    from vtms_ecu.canio.codec import InputDecoder
    from vtms_ecu.canio.dbc import load_database
    from vtms_ecu.recordings.logformats import read_frames

    decoder = InputDecoder(load_database())
    times: dict[str, list[float]] = {c: [] for c in SIGNALS.values()}
    values: dict[str, list[float]] = {c: [] for c in SIGNALS.values()}
    t0: int | None = None
    for f in read_frames(paths, ids=decoder.receive_ids):
        d = decoder.decode(f.arbitration_id, f.data, f.t_ns, f.is_extended)
        if d is None or not d.status.usable:
            continue
        t0 = f.t_ns if t0 is None else t0
        for sig, v in d.values.items():
            col = SIGNALS.get(sig)
            if col is None or not isinstance(v, (int, float)):
                continue  # a named value (the mechanical pump) is no duty
            times[col].append((f.t_ns - t0) * 1e-9)
            values[col].append(float(v))
    if t0 is None:
        raise DataError(f"{', '.join(map(str, paths))}: no usable input frame of the DBC")
    end = max(t[-1] for t in times.values() if t)
    grid = np.arange(0.0, end + 1e-9, SAMPLE_S)
    cols: dict[str, np.ndarray] = {"time_s": grid}
    for col, ts in times.items():
        if not ts:
            continue
        idx = np.searchsorted(np.asarray(ts), grid, side="right") - 1
        held = np.asarray(values[col])[np.clip(idx, 0, None)]
        cols[col] = np.where(idx >= 0, held, np.nan)
    return recording_from_frame(pd.DataFrame(cols), name or Path(paths[0]).stem)
