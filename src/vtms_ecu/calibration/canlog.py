"""CAN logs as calibration recordings: the input map's messages decoded into generic columns.

Frames are read by `vtms_ecu.recordings.read_frames` (any python-can log format) and decoded
by the product's own input path (`vtms_ecu.service.inputs.MappedInputs`: the map's DBC and
protection, E2E checked: a frame with a bad counter, CRC or MAC is not used). The default map
is the service's contract. Each input is sampled at 1 Hz by holding its last usable value.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from vtms_ecu.calibration.data import Recording, recording_from_frame
from vtms_ecu.errors import DataError

# SI input -> (generic column, SI -> the column's unit: rpm, bar, km/h, degC, %).
SIGNALS = {
    "engine_speed_rad_s": ("engine_speed_rpm", 30.0 / math.pi, 0.0),
    "bmep_Pa": ("bmep_bar", 1e-5, 0.0),
    "engine_running": ("engine_running", 1.0, 0.0),
    "vehicle_speed_m_s": ("vehicle_speed_kmh", 3.6, 0.0),
    "temp_ambient_K": ("ambient_temp_degC", 1.0, -273.15),
    "temp_coolant_engine_out_K": ("coolant_engine_out_degC", 1.0, -273.15),
    "coolant_pump_duty": ("coolant_pump_duty_pct", 100.0, 0.0),
    "fan_duty": ("fan_duty_pct", 100.0, 0.0),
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


def read_can_log(
    paths: Sequence[Path],
    name: str | None = None,
    inputs: str | Path | None = None,
    vehicle: object = None,
) -> Recording:
    """The inputs of ``inputs`` (an input map; None: the contract) from the logs at 1 Hz."""
    import pandas as pd

    from vtms_ecu.canio.dbc import load_database
    from vtms_ecu.inputmap import load_input_map
    from vtms_ecu.recordings.logformats import read_frames
    from vtms_ecu.service.inputs import MappedInputs
    from vtms_ecu.vehicle import Vehicle, load_vehicle

    veh = vehicle if isinstance(vehicle, Vehicle) else load_vehicle()
    input_map = load_input_map(
        inputs, load_database(), vehicle_max_torque_Nm=veh.engine.max_torque_Nm
    )
    mapped = MappedInputs(input_map, veh)
    times: dict[str, list[float]] = {c[0]: [] for c in SIGNALS.values()}
    values: dict[str, list[float]] = {c[0]: [] for c in SIGNALS.values()}
    t0: int | None = None
    for f in read_frames(paths, ids=mapped.receive_ids()):
        for source in mapped.on_data(f.arbitration_id, f.data, f.t_ns, f.is_extended):
            if not source.usable:
                continue
            t0 = f.t_ns if t0 is None else t0
            for quantity, v in source.values.items():
                entry = SIGNALS.get(quantity)
                if entry is None or v is None or isinstance(v, str):
                    continue  # a mechanical pump is no duty
                col, factor, offset = entry
                x = float(v) * factor + offset  # type: ignore[arg-type]
                if not math.isfinite(x):
                    continue  # not available: no sample
                times[col].append((f.t_ns - t0) * 1e-9)
                values[col].append(x)
    if t0 is None:
        raise DataError(f"{', '.join(map(str, paths))}: no usable input frame of the input map")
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
