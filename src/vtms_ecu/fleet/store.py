"""The results of a fleet job on disk: a partitioned Parquet dataset and a summary table.

    OUT/ticks/recording=<id>/part-0.parquet   one row per publish tick (`vehicle` a column)
    OUT/ticks/recording=<id>/_COMPLETE.json   written last: fingerprint and summary
    OUT/summary.parquet, OUT/summary.csv      one row per recording (failed ones too)

Each file is written to a hidden temporary name in its folder and renamed into place
(`os.replace`, atomic on POSIX file systems), the marker after the data; a partition is complete
iff its marker exists and its fingerprint matches the inputs. Parquet readers skip names starting
with `_` or `.`, so `pandas.read_parquet(OUT / "ticks")` sees `recording` as a partition column.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import pandas as pd

TICKS = "ticks"
PART = "part-0.parquet"
MARKER = "_COMPLETE.json"


def partition_dir(out: str | Path, recording_id: str) -> Path:
    return Path(out) / TICKS / f"recording={recording_id}"


def _atomic_write(path: Path, write) -> None:  # type: ignore[no-untyped-def]
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_partition(
    out: str | Path,
    recording_id: str,
    ticks: pd.DataFrame,
    fingerprint: str,
    summary: dict[str, object],
) -> Path:
    """Data first, then the marker: a crash in between leaves an incomplete partition."""
    folder = partition_dir(out, recording_id)
    marker = folder / MARKER
    marker.unlink(missing_ok=True)  # an older result is no longer complete while we rewrite
    _atomic_write(folder / PART, lambda tmp: ticks.to_parquet(tmp, index=False))
    record = {"fingerprint": fingerprint, "summary": summary}
    _atomic_write(marker, lambda tmp: Path(tmp).write_text(json.dumps(record) + "\n"))
    return folder


def remove_partition(out: str | Path, recording_id: str) -> None:
    """A failed recording leaves no stale result behind."""
    folder = partition_dir(out, recording_id)
    for name in (MARKER, PART):
        (folder / name).unlink(missing_ok=True)


def completed(out: str | Path, recording_id: str, fingerprint: str) -> dict[str, object] | None:
    """The stored summary when the partition is complete for these inputs, else None."""
    folder = partition_dir(out, recording_id)
    try:
        record = json.loads((folder / MARKER).read_text())
    except (OSError, ValueError):
        return None
    if record.get("fingerprint") != fingerprint or not (folder / PART).is_file():
        return None
    summary = record.get("summary")
    return summary if isinstance(summary, dict) else None


def read_ticks(out: str | Path, recordings: list[str] | None = None) -> pd.DataFrame:
    """The complete partitions (or the listed ones) as one frame with a `recording` column."""
    import pandas as pd

    root = Path(out) / TICKS
    frames = []
    names = recordings
    if names is None:
        names = sorted(
            p.name.removeprefix("recording=")
            for p in root.glob("recording=*")
            if (p / MARKER).is_file()
        )
    for name in names:
        frame = pd.read_parquet(partition_dir(out, name) / PART)
        frame.insert(0, "recording", name)
        frames.append(frame)
    if not frames:
        return pd.DataFrame()
    return pd.concat(frames, ignore_index=True)


def write_summary(out: str | Path, summary: pd.DataFrame) -> None:
    out = Path(out)
    _atomic_write(out / "summary.parquet", lambda tmp: summary.to_parquet(tmp, index=False))
    _atomic_write(out / "summary.csv", lambda tmp: summary.to_csv(tmp, index=False))


def read_summary(out: str | Path) -> pd.DataFrame:
    import pandas as pd

    return pd.read_parquet(Path(out) / "summary.parquet")
