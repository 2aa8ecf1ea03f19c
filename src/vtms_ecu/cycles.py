"""Speed traces to drive the model without CAN: legal cycles, constant speed, or a CSV file.

`load_cycle(spec)` returns `(time_s, vehicle_speed_m_s)`; km/h is converted here, once.

Accepted specs
    nedc                    New European Driving Cycle, 1180 s, 11.0 km
    wltc                    WLTC class 3b, 1800 s, 23.27 km
    constant:KMH:SECONDS    start at rest, accelerate at CONSTANT_ACCELERATION_M_S2 to KMH,
                            hold it; the trace ends at SECONDS (e.g. constant:120:3600)
    <path>.csv              header with `time_s` and `vehicle_speed_kmh` (other columns ignored)

The packaged cycles are 1 Hz, one km/h value per line. The NEDC file holds t = 1..1180 s (the
regulation's table has the vehicle at rest at t = 0, speed 15 km/h first reached at t = 15 s);
the WLTC file holds t = 0..1800 s.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import numpy.typing as npt

from vtms_ecu.errors import ConfigError, DataError

FloatArray = npt.NDArray[np.float64]

KMH = 1.0 / 3.6  # m/s per km/h
CONSTANT_ACCELERATION_M_S2 = 1.0  # ramp of constant:..., a brisk but ordinary drive-away
MAX_SPEED_KMH = 400.0
TIME_COLUMN = "time_s"
SPEED_COLUMN = "vehicle_speed_kmh"


@dataclass(frozen=True)
class _Packaged:
    resource: str  # file name under vtms_ecu/data/cycles
    first_time_s: float  # time of the first value in the file
    description: str


_PACKAGED = {
    "nedc": _Packaged("nedc.txt", 1.0, "New European Driving Cycle (1180 s)"),
    "wltc": _Packaged("wltc_class3b.txt", 0.0, "WLTC class 3b (1800 s)"),
}

ACCEPTED_FORMS = (
    f"{', '.join(_PACKAGED)}, constant:KMH:SECONDS (e.g. constant:120:3600), "
    f"or a path to a CSV file with columns {TIME_COLUMN},{SPEED_COLUMN}"
)


def available_cycles() -> dict[str, str]:
    """Names of the packaged cycles with a one-line description."""
    return {name: c.description for name, c in _PACKAGED.items()}


def load_cycle(spec: str) -> tuple[FloatArray, FloatArray]:
    """Time [s] and vehicle speed [m/s] for a cycle spec (see the module docstring)."""
    text = spec.strip()
    name = text.lower()
    if name in _PACKAGED:
        return _load_packaged(_PACKAGED[name])
    if name.startswith("constant:"):
        return _constant(text)
    path = Path(text)
    if text and path.is_file():
        return _load_csv(path)
    raise ConfigError(
        f"cycle {spec!r}: not a known cycle or an existing file; use {ACCEPTED_FORMS}"
    )


def _load_packaged(cycle: _Packaged) -> tuple[FloatArray, FloatArray]:
    data = (resources.files("vtms_ecu") / "data" / "cycles" / cycle.resource).read_text()
    speed_kmh = np.array([float(x) for x in data.split()], dtype=np.float64)
    time_s = cycle.first_time_s + np.arange(speed_kmh.size, dtype=np.float64)
    if cycle.first_time_s > 0.0:  # the cycle starts at rest at t = 0
        time_s = np.concatenate(([0.0], time_s))
        speed_kmh = np.concatenate(([0.0], speed_kmh))
    return time_s, speed_kmh * KMH


def _constant(spec: str) -> tuple[FloatArray, FloatArray]:
    parts = spec.split(":")
    form = "constant:KMH:SECONDS, e.g. constant:120:3600"
    if len(parts) != 3:
        raise ConfigError(f"cycle {spec!r}: expected {form}")
    try:
        speed_kmh, duration_s = float(parts[1]), float(parts[2])
    except ValueError:
        raise ConfigError(f"cycle {spec!r}: KMH and SECONDS must be numbers ({form})") from None
    if not (math.isfinite(speed_kmh) and 0.0 <= speed_kmh <= MAX_SPEED_KMH):
        raise ConfigError(f"cycle {spec!r}: KMH must lie in [0, {MAX_SPEED_KMH:g}]")
    ramp_s = speed_kmh * KMH / CONSTANT_ACCELERATION_M_S2
    if not (math.isfinite(duration_s) and duration_s > ramp_s and duration_s >= 1.0):
        raise ConfigError(
            f"cycle {spec!r}: SECONDS must be >= 1 and longer than the {ramp_s:.0f} s "
            f"ramp-up at {CONSTANT_ACCELERATION_M_S2:g} m/s2"
        )
    time_s = np.arange(math.floor(duration_s) + 1, dtype=np.float64)
    if time_s[-1] < duration_s:
        time_s = np.append(time_s, duration_s)
    speed_m_s = np.minimum(CONSTANT_ACCELERATION_M_S2 * time_s, speed_kmh * KMH)
    return time_s, speed_m_s


def _load_csv(path: Path) -> tuple[FloatArray, FloatArray]:
    try:
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            header = [h.strip() for h in reader.fieldnames or ()]
            if not header:
                raise DataError(
                    f"{path}: empty file (expected a header {TIME_COLUMN},{SPEED_COLUMN})"
                )
            for column in (TIME_COLUMN, SPEED_COLUMN):
                if column not in header:
                    raise DataError(
                        f"{path}: missing column {column!r} (header: {','.join(header)})"
                    )
            reader.fieldnames = header
            rows = [(reader.line_num, row[TIME_COLUMN], row[SPEED_COLUMN]) for row in reader]
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise DataError(f"{path}: cannot read: {exc}") from exc
    if len(rows) < 2:
        raise DataError(f"{path}: needs at least 2 data rows, got {len(rows)}")
    time_s = np.empty(len(rows))
    speed_kmh = np.empty(len(rows))
    for i, (line, t_text, v_text) in enumerate(rows):
        time_s[i] = _cell(path, line, TIME_COLUMN, t_text)
        speed_kmh[i] = _cell(path, line, SPEED_COLUMN, v_text)
        if speed_kmh[i] < 0.0:
            raise DataError(f"{path}:{line}: {SPEED_COLUMN} {v_text.strip()} is negative")
        if i and time_s[i] <= time_s[i - 1]:
            raise DataError(
                f"{path}:{line}: {TIME_COLUMN} {time_s[i]:g} s is not after the previous "
                f"{time_s[i - 1]:g} s (time must increase strictly)"
            )
    return time_s, speed_kmh * KMH


def _cell(path: Path, line: int, column: str, text: str | None) -> float:
    if text is None or not text.strip():
        raise DataError(f"{path}:{line}: {column} is empty")
    try:
        x = float(text)
    except ValueError:
        raise DataError(f"{path}:{line}: {column} {text!r} is not a number") from None
    if not math.isfinite(x):
        raise DataError(f"{path}:{line}: {column} is {text!r}, must be a finite number")
    return x
