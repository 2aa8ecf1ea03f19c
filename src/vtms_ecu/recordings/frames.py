"""A table in the generic column form -> the input frames of the DBC, at their cycle times.

Each input message is sampled on its own grid (``GenMsgCycleTime``: EngineData 20 ms, VehicleData
and CoolantData 100 ms) from the first to the last row of the table, except inside logging gaps
(more than :data:`~vtms_ecu.recordings.tables.MAX_GAP_S` without a row: nothing is known there,
so the log has a gap too, and the frames are bounded by the rows, never by the span of their
times): continuous signals are interpolated linearly between rows, ``engine_running`` is held
from the last row (derived from the engine speed when the table has none). A value outside the
DBC range is a DataError naming the column (tables checked by ``check_table`` have none), then
values are encoded strictly by :class:`~vtms_ecu.canio.codec.FrameEncoder`, which sets the E2E
counter and CRC. CoolantData is only sent when the table has a measured
coolant temperature (without it the service sees the sensor as missing, as on a car without it);
a missing pump duty is sent as ``MechanicalPump``, a missing fan duty as 0 %.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Collection
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

from vtms_ecu.errors import DataError

if TYPE_CHECKING:  # reading logs imports neither pandas nor cantools: only synthesis does
    import pandas as pd
    from cantools.database import Database

__all__ = ["Frame", "skipped_message", "table_frames"]

NS_PER_S = 1_000_000_000


class Frame(NamedTuple):
    """One CAN frame of a log: time in integer nanoseconds, classic or extended ID, classic
    CAN or CAN FD (``is_fd``: an FD frame even when its payload has 8 bytes or fewer)."""

    t_ns: int
    arbitration_id: int
    data: bytes
    is_extended: bool = False
    channel: int | str | None = None
    is_fd: bool = False


#: Fill value of CoolantPumpDuty without a column: the DBC's ``MechanicalPump`` (see below).
_MECHANICAL = "MechanicalPump"
# DBC signal -> (generic column, how to fill it when the column is absent)
_SOURCES: dict[str, tuple[str, float | str | None]] = {
    "EngineSpeed": ("engine_speed_rpm", None),
    "BMEP": ("bmep_bar", None),
    "EngineRunning": ("engine_running", None),
    "VehicleSpeed": ("vehicle_speed_kmh", None),
    "AmbientTemp": ("ambient_temp_degC", None),
    "CoolantTempEngineOut": ("coolant_engine_out_degC", None),
    "CoolantPumpDuty": ("coolant_pump_duty_pct", _MECHANICAL),
    "FanDuty": ("fan_duty_pct", 0.0),
}
_HELD = frozenset({"EngineRunning"})


def skipped_message(msg: Any, ids: Collection[int] | None, skipped: Counter[str]) -> bool:
    """True if a python-can message read from a log is not a wanted data frame: error and
    remote frames are counted in ``skipped`` by cause, frames of other IDs are not."""
    if msg.is_error_frame:
        skipped["error frame"] += 1
        return True
    if msg.is_remote_frame:
        skipped["remote frame"] += 1
        return True
    return ids is not None and msg.arbitration_id not in ids


def _sample(table: pd.DataFrame, column: str, t_s: np.ndarray, held: bool) -> np.ndarray:
    x = table["time_s"].to_numpy(float)
    y = table[column].to_numpy(float)
    ok = np.isfinite(y)
    x, y = x[ok], y[ok]
    if len(y) == 0:
        raise DataError(f"column {column} has no values")
    if held:
        idx = np.clip(np.searchsorted(x, t_s, side="right") - 1, 0, len(y) - 1)
        return y[idx]
    return np.interp(t_s, x, y)


def table_frames(table: pd.DataFrame, db: Database, start_ns: int = 0) -> list[Frame]:
    """All input frames for ``table`` (generic column form), sorted by time (stable by ID)."""
    from vtms_ecu.canio.codec import make_encoder
    from vtms_ecu.canio.dbc import COOLANT_PUMP_MECHANICAL, INPUT_MESSAGES

    if "engine_running" not in table.columns:
        from .tables import RUNNING_MIN_RPM

        table = table.assign(engine_running=(table["engine_speed_rpm"] >= RUNNING_MIN_RPM) * 1.0)
    from .tables import MAX_GAP_S

    rows_s = table["time_s"].to_numpy(float)
    if not (np.isfinite(rows_s).all() and (np.diff(rows_s) > 0).all() and rows_s[0] >= 0):
        raise DataError("time_s must be finite, >= 0 and increasing (see check_table)")
    cut = np.flatnonzero(np.diff(rows_s) > MAX_GAP_S)
    spans = list(zip(rows_s[np.r_[0, cut + 1]], rows_s[np.r_[cut, len(rows_s) - 1]], strict=True))
    frames: list[Frame] = []
    for name in INPUT_MESSAGES:
        message = db.get_message_by_name(name)
        if name == "CoolantData" and "coolant_engine_out_degC" not in table.columns:
            continue
        period_ns = round(message.cycle_time * 1e6)
        t_ns = np.concatenate(
            [
                np.arange(
                    -(-round(a * NS_PER_S) // period_ns),
                    int(b * NS_PER_S) // period_ns + 1,
                    dtype=np.int64,
                )
                * period_ns
                for a, b in spans
            ]
        )
        t_s = t_ns / NS_PER_S
        encoder = make_encoder(db, name)
        columns: dict[str, np.ndarray] = {}
        for signal_name in encoder.signal_names:
            column, default = _SOURCES[signal_name]
            signal = message.get_signal_by_name(signal_name)
            if column in table.columns:
                values = _sample(table, column, t_s, signal_name in _HELD)
                outside = ~((values >= signal.minimum) & (values <= signal.maximum))
                if outside.any():
                    raise DataError(
                        f"column {column}: {values[outside][0]:g} outside the DBC range "
                        f"{signal.minimum:g}..{signal.maximum:g} of {name}.{signal_name}"
                    )
            elif default is not None:
                fill = COOLANT_PUMP_MECHANICAL if default == _MECHANICAL else float(default)
                values = np.full(len(t_s), fill)
            else:
                raise DataError(f"the table has no column {column} for {name}.{signal_name}")
            columns[signal_name] = values
        names = list(columns)
        matrix = np.column_stack([columns[n] for n in names]).tolist()
        frame_id = encoder.frame_id
        for t, row in zip(t_ns.tolist(), matrix, strict=True):
            data = encoder.encode(dict(zip(names, row, strict=True)))
            frames.append(Frame(start_ns + t, frame_id, data))
    frames.sort(key=lambda f: f.t_ns)
    return frames
