"""The stored-state file, version 1: JSON, self-describing, checksummed; never pickle.

    {
      "format": "vtms_ecu.state",
      "version": 1,
      "sequence": 1234,                          # +1 per save of one service run and its successors
      "saved_wall_time_ns": 1765535280123456789, # UTC wall clock (time.time_ns) at the save
      "saved_utc": "2025-12-12T10:28:00.123456Z",# the same, for people (not read back)
      "vehicle": {"id": "...", "digest": "<sha256 of the vehicle file>"},
      "nodes_K": {"fire_deck": 363.15, ...},     # every node of model.params.NODES, kelvin
      "thermostat": {"pellet_K": 358.2, "opening": 0.12},
      "fan_on": false,
      "temp_ambient_K": 293.15,                  # ambient at the save (the soak's first ambient)
      "supervision": {...},                      # opaque JSON object from the service
      "sha256": "<hex>"
    }

`sha256` is the SHA-256 of the canonical JSON of every other member (sorted keys, no
whitespace, ASCII). Floats are written with Python's shortest round-trip repr, so a state
read back is bit-identical to the one saved. A monotonic time is not stored: it means nothing
across boots.

`decode` checks, in this order: size, UTF-8 and JSON (truncated or corrupt), format, version,
checksum, every field, vehicle identity, the saved time against now, the temperatures; the
first failure is the verdict. It never raises for bad bytes: a number too large for a float
(an integer of 400 digits) is implausible, and anything else the checks did not foresee is
corrupt. The sequence wraps from 2**63 - 1 to 1 (`next_sequence`).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import datetime, timezone
from enum import Enum
from typing import Any

import numpy as np

from vtms_ecu.model.network import State
from vtms_ecu.model.params import NODES, SOLIDS

FORMAT = "vtms_ecu.state"
VERSION = 1
MAX_FILE_BYTES = 1 << 20  # a state file is ~1.5 kB; anything near this is not one
# A clock may run a little ahead of the one that saved (NTP slew, a second controller): within
# this, "saved in the future" counts as "saved now". Beyond it the file cannot be trusted.
FUTURE_TOLERANCE_S = 60.0
ZERO_DEGC_K = 273.15
# Physically possible node temperatures [K]: the metal may reach the valve-bridge range of
# the DBC (750 degC), fluids and the pellet stay far below 250 degC; nothing under the car
# is colder than -60 degC.
SOLID_RANGE_K = (ZERO_DEGC_K - 60.0, ZERO_DEGC_K + 800.0)
FLUID_RANGE_K = (ZERO_DEGC_K - 60.0, ZERO_DEGC_K + 250.0)
_INT64_MAX = (1 << 63) - 1  # sequence and nanosecond times fit a signed 64-bit integer


class LoadStatus(Enum):
    """What reading a state file found. OK and RECALIBRATED carry a usable state."""

    OK = "ok"
    RECALIBRATED = "recalibrated"  # same vehicle id, another vehicle-file digest: accepted
    MISSING = "missing"
    UNREADABLE = "unreadable"
    TRUNCATED = "truncated"
    CORRUPT = "corrupt"
    WRONG_FORMAT = "wrong-format"
    WRONG_VERSION = "wrong-version"
    OTHER_VEHICLE = "other-vehicle"
    FUTURE_DATED = "future-dated"
    IMPLAUSIBLE = "implausible"
    NOT_A_FILE = "not-a-file"  # a FIFO, a device (a symlink to /dev/zero), a socket

    @property
    def usable(self) -> bool:
        return self in (LoadStatus.OK, LoadStatus.RECALIBRATED)


@dataclass(frozen=True)
class StoredState:
    """One saved snapshot: the model state and what identifies and dates it."""

    state: State
    vehicle_id: str
    vehicle_digest: str
    saved_wall_time_ns: int
    sequence: int
    temp_ambient_K: float
    supervision: Mapping[str, Any] = field(default_factory=dict)

    def age_s(self, now_wall_ns: int) -> float:
        return (now_wall_ns - self.saved_wall_time_ns) / 1e9


@dataclass(frozen=True)
class Decoded:
    """The verdict on a file's bytes. `document` is the parsed JSON object when there was one."""

    status: LoadStatus
    reason: str
    stored: StoredState | None = None
    document: Mapping[str, Any] | None = None
    checksum_ok: bool | None = None  # None: not reached


class _RejectError(Exception):
    def __init__(self, status: LoadStatus, reason: str) -> None:
        super().__init__(reason)
        self.status = status
        self.reason = reason


def next_sequence(sequence: int) -> int:
    """The sequence of the next save: +1, from 2**63 - 1 back to 1 (it fits int64)."""
    return sequence + 1 if 0 <= sequence < _INT64_MAX else 1


def utc_text(wall_time_ns: int) -> str:
    stamp = datetime.fromtimestamp(wall_time_ns // 1_000_000_000, tz=timezone.utc)
    micro = (wall_time_ns % 1_000_000_000) // 1000
    return stamp.strftime("%Y-%m-%dT%H:%M:%S") + f".{micro:06d}Z"


def _canonical(body: Mapping[str, Any]) -> bytes:
    text = json.dumps(
        body, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False
    )
    return text.encode("ascii")


def encode(stored: StoredState) -> bytes:
    """The file's bytes. Raises ValueError/TypeError for a state that must not be stored
    (non-finite values, a supervision mapping that is not plain JSON): a programming error."""
    s = stored.state
    temps = s.temps_K.tolist()
    if len(temps) != len(NODES):
        raise ValueError(f"expected {len(NODES)} node temperatures, got {len(temps)}")
    body: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "sequence": int(stored.sequence),
        "saved_wall_time_ns": int(stored.saved_wall_time_ns),
        "saved_utc": utc_text(int(stored.saved_wall_time_ns)),
        "vehicle": {"id": str(stored.vehicle_id), "digest": str(stored.vehicle_digest)},
        "nodes_K": dict(zip(NODES, temps, strict=True)),
        "thermostat": {"pellet_K": float(s.pellet_K), "opening": float(s.opening)},
        "fan_on": bool(s.fan_on),
        "temp_ambient_K": float(stored.temp_ambient_K),
        "supervision": dict(stored.supervision),
    }
    body["sha256"] = hashlib.sha256(_canonical(body)).hexdigest()
    # Readable layout; the checksum does not depend on it.
    return (json.dumps(body, indent=1, ensure_ascii=True, allow_nan=False) + "\n").encode("ascii")


def decode(
    data: bytes,
    *,
    vehicle_id: str | None,
    vehicle_digest: str | None,
    now_wall_ns: int | None,
) -> Decoded:
    """Judge a file's bytes. None for vehicle_id/digest or now skips that check (inspection)."""
    document: Mapping[str, Any] | None = None
    checksum_ok: bool | None = None
    try:
        document = _parse(data)
        _header(document)
        checksum_ok = _checksum(document)
        if not checksum_ok:
            raise _RejectError(
                LoadStatus.CORRUPT, "checksum mismatch (the content was altered or half-written)"
            )
        stored = _fields(document)
        status, reason = _identity(stored, vehicle_id, vehicle_digest)
        _dated(stored, now_wall_ns)
        _plausible(stored)
    except _RejectError as rej:
        return Decoded(rej.status, rej.reason, None, document, checksum_ok)
    except Exception as exc:  # a check that did not foresee this content: never a traceback
        return Decoded(
            LoadStatus.CORRUPT,
            f"cannot be decoded ({type(exc).__name__}: {str(exc)[:80]})",
            None,
            document,
            checksum_ok,
        )
    return Decoded(status, reason, stored, document, checksum_ok)


def _parse(data: bytes) -> Mapping[str, Any]:
    if not data.strip():
        raise _RejectError(LoadStatus.TRUNCATED, "empty file")
    if len(data) > MAX_FILE_BYTES:
        raise _RejectError(LoadStatus.CORRUPT, f"{len(data)} bytes, far too large for a state file")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _RejectError(LoadStatus.CORRUPT, f"not UTF-8 text (byte {exc.start})") from None
    try:
        doc = json.loads(text, parse_constant=_no_constant)
    except json.JSONDecodeError as exc:
        # A writer of this format always ends the document with "}": text that stops inside
        # a string, or anywhere before that brace, is the start of a file that was cut off.
        body = text.rstrip()
        if (
            exc.pos >= len(body)
            or exc.msg.startswith("Unterminated string")
            or not body.endswith("}")
        ):
            raise _RejectError(LoadStatus.TRUNCATED, f"JSON ends early ({exc.msg})") from None
        raise _RejectError(
            LoadStatus.CORRUPT, f"not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}"
        ) from None
    except (ValueError, RecursionError) as exc:  # NaN/Infinity, absurd nesting
        raise _RejectError(
            LoadStatus.CORRUPT, f"not a state file ({type(exc).__name__}: {exc})"
        ) from None
    if not isinstance(doc, dict):
        raise _RejectError(
            LoadStatus.WRONG_FORMAT, f"top level is a JSON {type(doc).__name__}, not an object"
        )
    return doc


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a number a state file may hold")


def _header(doc: Mapping[str, Any]) -> None:
    fmt = doc.get("format")
    if fmt != FORMAT:
        raise _RejectError(LoadStatus.WRONG_FORMAT, f"format {fmt!r}, expected {FORMAT!r}")
    version = doc.get("version")
    if version != VERSION or isinstance(version, bool):
        raise _RejectError(
            LoadStatus.WRONG_VERSION, f"version {version!r}, this build reads version {VERSION}"
        )


def _checksum(doc: Mapping[str, Any]) -> bool:
    expected = doc.get("sha256")
    if not isinstance(expected, str):
        raise _RejectError(LoadStatus.CORRUPT, "no sha256 member")
    body = {k: v for k, v in doc.items() if k != "sha256"}
    try:
        actual = hashlib.sha256(_canonical(body)).hexdigest()
    except (ValueError, TypeError, RecursionError):
        return False
    return actual == expected.lower()


def _fields(doc: Mapping[str, Any]) -> StoredState:
    seq = _integer(doc, "sequence")
    saved_ns = _integer(doc, "saved_wall_time_ns")
    vehicle = _object(doc, "vehicle")
    vid, digest = vehicle.get("id"), vehicle.get("digest")
    if not isinstance(vid, str) or not vid or not isinstance(digest, str):
        raise _RejectError(
            LoadStatus.CORRUPT, "vehicle: expected {id: non-empty string, digest: string}"
        )
    nodes = _object(doc, "nodes_K")
    if set(nodes) != set(NODES):
        missing = sorted(set(NODES) - set(nodes))
        extra = sorted(set(nodes) - set(NODES))
        raise _RejectError(
            LoadStatus.CORRUPT,
            f"nodes_K: missing {missing}, unknown {extra} (this build has {len(NODES)} nodes)",
        )
    temps = [_number(nodes, name, "nodes_K.") for name in NODES]
    th = _object(doc, "thermostat")
    pellet = _number(th, "pellet_K", "thermostat.")
    opening = _number(th, "opening", "thermostat.")
    fan_on = doc.get("fan_on")
    if not isinstance(fan_on, bool):
        raise _RejectError(LoadStatus.CORRUPT, f"fan_on: expected true or false, got {fan_on!r}")
    ambient = _number(doc, "temp_ambient_K", "")
    supervision = _object(doc, "supervision")
    state = State.from_temps(np.array(temps), pellet, opening, fan_on)
    return StoredState(state, vid, digest, saved_ns, seq, ambient, supervision)


def _identity(
    stored: StoredState, vehicle_id: str | None, digest: str | None
) -> tuple[LoadStatus, str]:
    if vehicle_id is not None and stored.vehicle_id != vehicle_id:
        raise _RejectError(
            LoadStatus.OTHER_VEHICLE,
            f"saved for vehicle {stored.vehicle_id!r}, this service runs {vehicle_id!r}",
        )
    if digest is not None and stored.vehicle_digest != digest:
        # The same vehicle with a re-calibrated file: temperatures are physical quantities of
        # the same engine and remain the best start; the start check compares them with the
        # measurement anyway.
        return LoadStatus.RECALIBRATED, (
            f"vehicle file changed since the save (digest {stored.vehicle_digest[:12]} -> "
            f"{digest[:12]}); temperatures accepted"
        )
    return LoadStatus.OK, "ok"


def _dated(stored: StoredState, now_wall_ns: int | None) -> None:
    if stored.saved_wall_time_ns <= 0:
        raise _RejectError(
            LoadStatus.CORRUPT, f"saved_wall_time_ns {stored.saved_wall_time_ns} is not a time"
        )
    if now_wall_ns is None:
        return
    ahead_s = -stored.age_s(now_wall_ns)
    if ahead_s > FUTURE_TOLERANCE_S:
        raise _RejectError(
            LoadStatus.FUTURE_DATED,
            f"saved at {utc_text(stored.saved_wall_time_ns)}, {ahead_s:.0f} s after now "
            f"({utc_text(now_wall_ns)}): the clock or the file is wrong",
        )


def _plausible(stored: StoredState) -> None:
    s = stored.state
    for name, temp in zip(NODES, s.temps_K.tolist(), strict=True):
        lo, hi = SOLID_RANGE_K if name in SOLIDS else FLUID_RANGE_K
        if not lo <= temp <= hi:
            raise _RejectError(
                LoadStatus.IMPLAUSIBLE,
                f"nodes_K.{name} = {temp!r} K outside [{lo:.2f}, {hi:.2f}] K",
            )
    lo, hi = FLUID_RANGE_K
    if not lo <= s.pellet_K <= hi:
        raise _RejectError(
            LoadStatus.IMPLAUSIBLE,
            f"thermostat.pellet_K = {s.pellet_K!r} K outside [{lo:.2f}, {hi:.2f}] K",
        )
    if not lo <= stored.temp_ambient_K <= ZERO_DEGC_K + 80.0:
        raise _RejectError(
            LoadStatus.IMPLAUSIBLE, f"temp_ambient_K = {stored.temp_ambient_K!r} K is no ambient"
        )
    if not 0.0 <= s.opening <= 1.0:
        raise _RejectError(
            LoadStatus.IMPLAUSIBLE, f"thermostat.opening = {s.opening!r} outside [0, 1]"
        )


def _object(doc: Mapping[str, Any], key: str) -> Mapping[str, Any]:
    value = doc.get(key)
    if not isinstance(value, dict):
        raise _RejectError(
            LoadStatus.CORRUPT, f"{key}: expected a JSON object, got {type(value).__name__}"
        )
    return value


def _integer(doc: Mapping[str, Any], key: str) -> int:
    value = doc.get(key)
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= _INT64_MAX:
        raise _RejectError(
            LoadStatus.CORRUPT, f"{key}: expected an integer in [0, 2**63), got {value!r}"
        )
    return value


def _number(doc: Mapping[str, Any], key: str, where: str) -> float:
    value = doc.get(key)
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _RejectError(LoadStatus.CORRUPT, f"{where}{key}: expected a number, got {value!r}")
    try:
        x = float(value)
    except OverflowError:  # an integer beyond any float, e.g. 10**400
        raise _RejectError(
            LoadStatus.IMPLAUSIBLE, f"{where}{key}: an integer of {len(str(value))} digits"
        ) from None
    if not math.isfinite(x):
        raise _RejectError(LoadStatus.IMPLAUSIBLE, f"{where}{key}: {x!r} is not finite")
    return x


__all__ = [
    "FORMAT",
    "FUTURE_TOLERANCE_S",
    "VERSION",
    "Decoded",
    "LoadStatus",
    "StoredState",
    "decode",
    "encode",
    "next_sequence",
    "utc_text",
]
