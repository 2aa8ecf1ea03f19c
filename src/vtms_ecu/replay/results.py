"""Replay results as the tools read them: units, value tables and the absolute start time.

* ``.parquet`` (pyarrow, the ``parquet`` extra): each column's unit in its field metadata
  (``unit``), and under the schema key ``vtms_ecu`` a JSON record: units, value tables, the
  start time (UTC, ISO 8601, and ns since the epoch) and the vtms_ecu version;
* ``.csv``: the table as before, and beside it ``<name>.csv.meta.json`` with the same record;
* ``.mf4`` (asammdf, the ``mf4`` extra): one channel group, every signal with its unit and
  comment, qualifiers and ServiceMode with their DBC value tables as text conversions, the
  header's start time at the first row, so that asammdf shows it next to the raw log.

Units and value tables come from the DBC (a column that is a DBC signal gets that signal's);
``time_s`` is in s from the first row. The start is absolute only when the log's clock is
(candump, BLF and most others log UTC): a frame time before 2000 is a relative time base, and
then the start is written as unknown (null) rather than guessed.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING

from vtms_ecu.errors import DataError
from vtms_ecu.extras import require

if TYPE_CHECKING:
    from cantools.database import Database

    from .engine import ReplayResult

__all__ = [
    "META_KEY",
    "RESULT_FORMATS",
    "ResultFormat",
    "ResultsMeta",
    "result_format",
    "results_meta",
    "write_results",
]

#: Parquet schema-metadata key (and the CSV sidecar's content) of :class:`ResultsMeta`.
META_KEY = "vtms_ecu"
_NS = 1_000_000_000
#: Frame times before this (2000-01-01 UTC) are a relative time base, not UTC.
_EPOCH_2000_NS = 946_684_800 * _NS


@dataclass(frozen=True)
class ResultsMeta:
    """What a results file says about its columns and its time."""

    units: Mapping[str, str]
    value_tables: Mapping[str, Mapping[int, str]]
    comments: Mapping[str, str]
    start_ns: int | None  # UTC since the epoch of the row with time_s 0; None: unknown

    @property
    def start_utc(self) -> datetime | None:
        if self.start_ns is None:
            return None
        return datetime.fromtimestamp(self.start_ns / _NS, tz=timezone.utc)

    def as_json(self) -> dict[str, object]:
        from vtms_ecu import __version__

        start = self.start_utc
        return {
            "format": "vtms_ecu.replay_results",
            "version": 1,
            "producer": f"vtms-ecu {__version__}",
            "start_utc": None if start is None else start.isoformat(timespec="microseconds"),
            "start_ns": self.start_ns,
            "time_column": "time_s",
            "units": dict(self.units),
            "value_tables": {
                name: {str(k): v for k, v in table.items()}
                for name, table in self.value_tables.items()
            },
        }


def results_meta(result: ReplayResult, db: Database) -> ResultsMeta:
    """Units, value tables and comments of the result's columns from ``db``; its start."""
    signals = {s.name: s for m in db.messages for s in m.signals}
    units: dict[str, str] = {}
    tables: dict[str, dict[int, str]] = {}
    comments: dict[str, str] = {}
    for column in result.table.columns:
        if column == "time_s":
            units[column] = "s"
            comments[column] = "time from the first published row"
            continue
        signal = signals.get(column)
        if signal is None:
            continue
        units[column] = signal.unit or ""
        if signal.comment:
            comments[column] = str(signal.comment)
        # Value tables name raw values: they hold in DBC units for scale 1, offset 0 only (not
        # CoolantPumpDuty's raw 255 "MechanicalPump" at 0.5 %/bit).
        plain = signal.scale == 1 and signal.offset == 0
        if signal.choices and plain and not _is_bit_list(signal.choices):
            tables[column] = {int(k): str(v) for k, v in signal.choices.items()}
    start = result.start_ns
    absolute = start is not None and start >= _EPOCH_2000_NS
    return ResultsMeta(units, tables, comments, start if absolute else None)


def _is_bit_list(choices: Mapping[int, object]) -> bool:
    """FaultFlags-style tables name single bits (powers of two), not values."""
    keys = [int(k) for k in choices if int(k) != 0]
    return len(keys) > 2 and all(k & (k - 1) == 0 for k in keys)


def _write_parquet(result: ReplayResult, path: Path, meta: ResultsMeta) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(result.table, preserve_index=False)
    fields = [
        f.with_metadata({"unit": meta.units[f.name]}) if f.name in meta.units else f
        for f in table.schema
    ]
    metadata = dict(table.schema.metadata or {})
    metadata[META_KEY.encode()] = json.dumps(meta.as_json()).encode()
    table = table.cast(pa.schema(fields, metadata=metadata))
    pq.write_table(table, path)


def _write_csv(result: ReplayResult, path: Path, meta: ResultsMeta) -> None:
    result.table.to_csv(path, index=False)
    sidecar(path).write_text(json.dumps(meta.as_json(), indent=1) + "\n", encoding="utf-8")


def sidecar(csv_path: str | Path) -> Path:
    """Where the metadata of a CSV results file is: ``<name>.csv.meta.json``."""
    p = Path(csv_path)
    return p.with_name(p.name + ".meta.json")


def _write_mf4(result: ReplayResult, path: Path, meta: ResultsMeta) -> None:
    import numpy as np
    from asammdf import MDF, Signal

    table = result.table
    t = table["time_s"].to_numpy(float)
    signals = []
    for column in table.columns:
        if column == "time_s":
            continue
        values = table[column].to_numpy()
        conversion = None
        vt = meta.value_tables.get(column)
        if vt and np.isfinite(values.astype(float)).all():  # NaN (no input yet): no text
            values = values.astype(np.int64)
            conversion = {f"val_{i}": k for i, k in enumerate(vt)}
            conversion.update({f"text_{i}": v.encode() for i, v in enumerate(vt.values())})
            conversion["default"] = b""
        signals.append(
            Signal(
                samples=values,
                timestamps=t,
                name=column,
                unit=meta.units.get(column, ""),
                comment=meta.comments.get(column, ""),
                conversion=conversion,
            )
        )
    mdf = MDF(version="4.10")
    mdf.append(signals, comment="vtms_ecu replay results: one sample per publish tick")
    start = meta.start_utc
    if start is not None:
        mdf.header.start_time = start
    mdf.header.comment = json.dumps(meta.as_json())
    mdf.save(path, overwrite=True)
    mdf.close()


@dataclass(frozen=True)
class ResultFormat:
    suffix: str
    extra: str | None  # the install extra it needs besides the offline one

    def require(self, purpose: str) -> None:
        if self.extra is not None:
            require(self.extra, purpose)


#: Suffix -> results format (the writer is picked by :func:`write_results`).
RESULT_FORMATS: dict[str, ResultFormat] = {
    ".parquet": ResultFormat(".parquet", "parquet"),
    ".csv": ResultFormat(".csv", None),
    ".mf4": ResultFormat(".mf4", "mf4"),
}
_WRITERS = {".parquet": _write_parquet, ".csv": _write_csv, ".mf4": _write_mf4}


def result_format(path: str | Path) -> ResultFormat:
    """The format of a results path by suffix; DataError for another suffix."""
    p = Path(path)
    try:
        return RESULT_FORMATS[p.suffix.lower()]
    except KeyError:
        known = ", ".join(RESULT_FORMATS)
        raise DataError(f"{p}: results are written as {known}, not {p.suffix!r}") from None


def write_results(result: ReplayResult, path: str | Path, db: Database | None = None) -> Path:
    """Write ``result`` to ``path`` in the format of its suffix, with units and start time."""
    from vtms_ecu.canio.dbc import load_database

    p = Path(path)
    fmt = result_format(p)
    fmt.require(f"writing {p}")
    meta = results_meta(result, db if db is not None else load_database())
    try:
        _WRITERS[fmt.suffix](result, p, meta)
    except OSError as exc:
        raise DataError(f"{p}: cannot write the results ({exc})") from exc
    return p
