"""Measured recordings and CAN logs: import presets, the log-format registry, frame synthesis.

* :func:`read_recording` (``tables``): a measured table -> a DataFrame in the generic columns;
* :func:`table_frames` (``frames``): that DataFrame -> the DBC input frames with E2E;
* :func:`read_frames` / :func:`write_log` (``logformats``): CAN logs by suffix, tolerant;
* :func:`import_recording`: the three together, what ``vtms-ecu import`` runs.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .frames import Frame, table_frames
    from .logformats import LOG_FORMATS, ReadStats, log_format, read_frames, write_log
    from .tables import (
        GENERIC_COLUMNS,
        OPTIONAL_COLUMNS,
        PHYSICAL_RANGES,
        PRESETS,
        check_table,
        read_recording,
    )

__all__ = [
    "GENERIC_COLUMNS",
    "LOG_FORMATS",
    "OPTIONAL_COLUMNS",
    "PHYSICAL_RANGES",
    "PRESETS",
    "PRESET_NAMES",
    "Frame",
    "ImportSummary",
    "ReadStats",
    "check_table",
    "import_recording",
    "log_format",
    "read_frames",
    "read_recording",
    "table_frames",
    "write_log",
]

#: The names of :data:`PRESETS`, known without importing pandas (for the CLI's help).
PRESET_NAMES: tuple[str, ...] = ("generic", "carobd", "kit-seat-leon")

# Name -> submodule. Imported on first use, so that reading and writing CAN logs (the core
# install) never imports pandas, which only the tables need (the offline extra).
_LAZY = {
    "Frame": "frames",
    "table_frames": "frames",
    "LOG_FORMATS": "logformats",
    "ReadStats": "logformats",
    "log_format": "logformats",
    "read_frames": "logformats",
    "write_log": "logformats",
    "GENERIC_COLUMNS": "tables",
    "OPTIONAL_COLUMNS": "tables",
    "PHYSICAL_RANGES": "tables",
    "PRESETS": "tables",
    "check_table": "tables",
    "read_recording": "tables",
}


def __getattr__(name: str) -> object:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


@dataclass(frozen=True)
class ImportSummary:
    rows: int
    duration_s: float
    frames: int
    messages: tuple[str, ...]
    out: Path
    repairs: tuple[str, ...] = ()  # what check_table repaired in the table, one line each


def import_recording(
    table: str | Path,
    preset: str,
    out: str | Path,
    vehicle: object = None,
    db: object = None,
    **options: float,
) -> ImportSummary:
    """Read ``table`` with ``preset``, synthesise the input frames, write the log ``out``."""
    from vtms_ecu.canio.dbc import load_database
    from vtms_ecu.vehicle import Vehicle

    from .frames import table_frames
    from .logformats import log_format, write_log
    from .tables import read_recording

    out_path = Path(out)
    log_format(out_path)  # an unknown suffix fails before the work
    veh = vehicle if isinstance(vehicle, Vehicle) else None
    df = read_recording(table, preset, veh, **options)
    database = db if db is not None else load_database()
    frames = table_frames(df, database)  # type: ignore[arg-type]
    write_log(out_path, frames)
    ids = {f.arbitration_id for f in frames}
    names = tuple(m.name for m in database.messages if m.frame_id in ids)  # type: ignore[attr-defined]
    repairs = tuple(df.attrs.get("repairs", ()))
    return ImportSummary(
        len(df), float(df["time_s"].iloc[-1]), len(frames), names, out_path, repairs
    )
