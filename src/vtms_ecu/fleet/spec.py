"""Which recordings a fleet job covers: files, globs or a manifest CSV, one spec per recording.

A manifest is a CSV file with a header; `path` is required, the rest optional:

    path,vehicle,preset,tags,id
    kit_seat_leon/2018-02-14_Seat_Leon_RT_S_Normal.csv,seat_leon.toml,kit-seat-leon,season=winter
    logs/trip_0001.blf,,,driver=a;site=north

Relative paths (recording and vehicle) are relative to the manifest's folder. An empty vehicle
means the job's default vehicle, an empty preset the default for the file's suffix. `tags` are
`key=value` pairs separated by `;`. `id` names the recording in the results (default: the file's
stem, made unique with its folder name where two stems collide).
"""

from __future__ import annotations

import csv
import glob
import hashlib
import os
import re
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

from vtms_ecu.errors import ConfigError, DataError

# Suffix -> preset used when neither the manifest nor the command line names one.
CAN_LOG_SUFFIXES = (".log", ".asc", ".blf", ".trc", ".mf4")
DEFAULT_PRESET_BY_SUFFIX = {
    **{suffix: "can" for suffix in CAN_LOG_SUFFIXES},
    ".csv": "generic",
}
MANIFEST_COLUMNS = ("path", "vehicle", "preset", "tags", "id")
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


@dataclass(frozen=True)
class RecordingSpec:
    """One recording of a fleet job: everything a worker needs to process it on its own."""

    id: str  # unique within the job; the partition name of its results
    path: str  # absolute path, as seen by the workers (shared storage on a real cluster)
    preset: str  # how to read it: "can" (a CAN log), "generic", or an import preset
    vehicle: str | None = None  # vehicle file; None: the packaged reference vehicle
    tags: tuple[tuple[str, str], ...] = field(default=())

    def fingerprint(self, vehicle_digest: str, task: str) -> str:
        """What makes a stored result current: the input's bytes' identity and the work done."""
        try:
            st = os.stat(self.path)
            stamp = f"{st.st_size}:{st.st_mtime_ns}"
        except OSError:
            stamp = "missing"
        text = "|".join((self.path, stamp, self.preset, vehicle_digest, task, repr(self.tags)))
        return hashlib.sha256(text.encode()).hexdigest()[:32]


def safe_id(text: str) -> str:
    """A recording id usable as a folder name on every file system."""
    cleaned = _UNSAFE.sub("_", text).strip("._")
    return cleaned or "recording"


def parse_tags(text: str, where: str) -> tuple[tuple[str, str], ...]:
    tags: list[tuple[str, str]] = []
    for item in filter(None, (part.strip() for part in text.split(";"))):
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"{where}: tag {item!r} is not key=value")
        tags.append((key.strip(), value.strip()))
    return tuple(sorted(tags))


def default_preset(path: str) -> str:
    suffix = Path(path).suffix.lower()
    if suffix not in DEFAULT_PRESET_BY_SUFFIX:
        raise ConfigError(
            f"{path}: no preset for suffix {suffix or '(none)'!r}; give one with --preset "
            f"or in the manifest (suffixes: {', '.join(DEFAULT_PRESET_BY_SUFFIX)})"
        )
    return DEFAULT_PRESET_BY_SUFFIX[suffix]


def expand_inputs(
    inputs: list[str], preset: str | None = None, vehicle: str | None = None
) -> list[RecordingSpec]:
    """Files and globs (sorted, each file once) into specs with the job's defaults."""
    paths: list[str] = []
    for item in inputs:
        if glob.has_magic(item):
            matches = sorted(glob.glob(item, recursive=True))
            if not matches:
                raise ConfigError(f"{item}: the pattern matches no file")
            paths.extend(m for m in matches if os.path.isfile(m))
        elif os.path.isfile(item):
            paths.append(item)
        else:
            raise ConfigError(f"{item}: no such file")
    seen: set[str] = set()
    specs = []
    for p in paths:
        absolute = os.path.abspath(p)
        if absolute in seen:
            continue
        seen.add(absolute)
        specs.append(
            RecordingSpec(
                id="",
                path=absolute,
                preset=preset or default_preset(absolute),
                vehicle=os.path.abspath(vehicle) if vehicle else None,
            )
        )
    return assign_ids(specs)


def read_manifest(
    path: str | Path, preset: str | None = None, vehicle: str | None = None
) -> list[RecordingSpec]:
    """A manifest CSV into specs; `preset`/`vehicle` fill the empty cells."""
    manifest = Path(path)
    try:
        text = manifest.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise ConfigError(f"manifest {manifest}: cannot read ({exc.strerror or exc})") from exc
    rows = list(csv.DictReader(text.splitlines()))
    header = [h.strip() for h in (csv.DictReader(text.splitlines()).fieldnames or [])]
    if "path" not in header:
        raise DataError(f"manifest {manifest}: no 'path' column (columns: {', '.join(header)})")
    unknown = sorted(set(header) - set(MANIFEST_COLUMNS))
    if unknown:
        raise DataError(
            f"manifest {manifest}: unknown column(s) {', '.join(unknown)} "
            f"(known: {', '.join(MANIFEST_COLUMNS)})"
        )
    base = manifest.parent
    specs = []
    for line, row in enumerate(rows, start=2):
        cells = {k.strip(): (v or "").strip() for k, v in row.items() if k is not None}
        where = f"manifest {manifest}, line {line}"
        if not cells.get("path"):
            raise DataError(f"{where}: empty path")
        rec = str((base / cells["path"]).resolve())
        veh = cells.get("vehicle") or None
        specs.append(
            RecordingSpec(
                id=safe_id(cells["id"]) if cells.get("id") else "",
                path=rec,
                preset=cells.get("preset") or preset or default_preset(rec),
                vehicle=str((base / veh).resolve())
                if veh
                else (os.path.abspath(vehicle) if vehicle else None),
                tags=parse_tags(cells.get("tags", ""), where),
            )
        )
    if not specs:
        raise DataError(f"manifest {manifest}: no recordings listed")
    return assign_ids(specs)


def assign_ids(specs: list[RecordingSpec]) -> list[RecordingSpec]:
    """Give every spec without an id its file stem; colliding stems get their folder prefixed."""
    stems = Counter(Path(s.path).stem for s in specs if not s.id)
    out: list[RecordingSpec] = []
    for s in specs:
        if s.id:
            out.append(s)
            continue
        p = Path(s.path)
        name = p.stem if stems[p.stem] == 1 else f"{p.parent.name}__{p.stem}"
        out.append(replace(s, id=safe_id(name)))
    counts = Counter(s.id for s in out)
    dup = sorted(i for i, n in counts.items() if n > 1)
    if dup:
        raise ConfigError(f"recording ids are not unique: {', '.join(dup)} (set 'id' per row)")
    return out
