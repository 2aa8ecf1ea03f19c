"""The state file on disk: atomic replacement, reading with a verdict, setting bad files aside.

A save writes the bytes to a temporary file in the same directory, fsyncs it, renames it
over the state file and fsyncs the directory: after a crash or a power cut at any moment the
path holds either the previous complete file or the new complete file, never a mixture.
Leftover temporary files of an interrupted save are ignored and cleaned up by the next save.

A file that cannot be used (corrupt, truncated, other version or vehicle, dated in the future)
is renamed to ``<name>.<verdict>-<UTC time>`` beside it, so that nobody's evidence is lost and
the next save does not overwrite it; the service then starts cold.
"""

from __future__ import annotations

import contextlib
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from vtms_ecu.errors import StateFileError
from vtms_ecu.persistence.fileformat import (
    MAX_FILE_BYTES,
    Decoded,
    LoadStatus,
    decode,
    utc_text,
)
from vtms_ecu.safeio import FileTooLargeError, NotRegularFileError, read_regular

__all__ = ["LoadOutcome", "read_state", "set_aside", "write_atomic"]

_log = logging.getLogger(__name__)
_TEMP_PREFIX = ".vtms-state-"


def write_atomic(path: Path, data: bytes) -> None:
    """Replace `path` by `data` atomically and durably; raises OSError on failure."""
    directory = path.parent
    fd, tmp_name = tempfile.mkstemp(prefix=_TEMP_PREFIX, suffix=".tmp", dir=directory)
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    _fsync_directory(directory)


def _fsync_directory(directory: Path) -> None:
    dir_fd = os.open(directory, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def remove_stale_temporaries(directory: Path) -> int:
    """Delete temporary files an interrupted save left behind; returns how many."""
    removed = 0
    with contextlib.suppress(OSError):
        for tmp in directory.glob(f"{_TEMP_PREFIX}*.tmp"):
            with contextlib.suppress(OSError):
                tmp.unlink()
                removed += 1
    return removed


@dataclass(frozen=True)
class LoadOutcome:
    """What start-up found at the state-file path, and where a bad file was put."""

    path: Path
    decoded: Decoded
    set_aside_as: Path | None = None

    @property
    def status(self) -> LoadStatus:
        return self.decoded.status

    @property
    def usable(self) -> bool:
        return self.decoded.status.usable

    def log_line(self) -> str:
        """The one line start-up logs about the state file."""
        d = self.decoded
        if d.stored is not None:
            saved = utc_text(d.stored.saved_wall_time_ns)
            note = "" if d.status is LoadStatus.OK else f"; {d.reason}"
            return (
                f"state file {self.path}: {d.status.value}, saved {saved}"
                f" (sequence {d.stored.sequence}){note}"
            )
        aside = f"; kept as {self.set_aside_as.name}" if self.set_aside_as is not None else ""
        return f"state file {self.path}: {d.status.value} ({d.reason}){aside}; cold start"


def read_state(
    path: Path,
    *,
    vehicle_id: str | None,
    vehicle_digest: str | None,
    now_wall_ns: int | None,
) -> Decoded:
    """Read and judge the file; never raises for what is (or is not) at the path.

    Only a regular file of at most MAX_FILE_BYTES is read (:func:`vtms_ecu.safeio.read_regular`:
    no hang on a FIFO, no gigabytes from a symlink to /dev/zero): anything else is NOT_A_FILE
    or CORRUPT, set aside at start-up like a corrupt file.
    """
    try:
        data = read_regular(path, MAX_FILE_BYTES)
    except FileNotFoundError:
        return Decoded(LoadStatus.MISSING, "no file")
    except NotRegularFileError as exc:
        return Decoded(LoadStatus.NOT_A_FILE, str(exc.strerror))
    except FileTooLargeError as exc:
        return Decoded(LoadStatus.CORRUPT, f"{exc.strerror}: far too large for a state file")
    except OSError as exc:
        return Decoded(LoadStatus.UNREADABLE, f"cannot read ({exc.strerror or exc})")
    return decode(
        data, vehicle_id=vehicle_id, vehicle_digest=vehicle_digest, now_wall_ns=now_wall_ns
    )


def set_aside(path: Path, status: LoadStatus, now_wall_ns: int) -> Path | None:
    """Rename a bad state file beside itself; None if it could not be moved (or is gone)."""
    stamp = utc_text(now_wall_ns).replace(":", "").replace("-", "")[:15] + "Z"
    target = path.with_name(f"{path.name}.{status.value}-{stamp}")
    n = 1
    while os.path.lexists(target):
        n += 1
        target = path.with_name(f"{path.name}.{status.value}-{stamp}-{n}")
    try:
        os.replace(path, target)
    except OSError as exc:
        _log.warning("state file %s: could not be set aside (%s)", path, exc.strerror or exc)
        return None
    with contextlib.suppress(OSError):
        _fsync_directory(path.parent)
    return target


def load_for_start(
    path: Path, *, vehicle_id: str, vehicle_digest: str, now_wall_ns: int
) -> LoadOutcome:
    """Start-up: read the file, set a bad one aside, log one line. Never raises."""
    decoded = read_state(
        path, vehicle_id=vehicle_id, vehicle_digest=vehicle_digest, now_wall_ns=now_wall_ns
    )
    aside = None
    if not decoded.status.usable and os.path.lexists(path) and not path.is_dir():
        aside = set_aside(path, decoded.status, now_wall_ns)  # a FIFO or a symlink: the entry
    outcome = LoadOutcome(path, decoded, aside)
    if decoded.status in (LoadStatus.OK, LoadStatus.MISSING):  # a first start is no fault
        _log.info(outcome.log_line())
    else:
        _log.warning(outcome.log_line())
    remove_stale_temporaries(path.parent)
    return outcome


def check_state_path(path: Path) -> None:
    """Fail at start-up, before the loop, when the state file can never be written."""
    directory = path.parent
    if not directory.is_dir():
        raise StateFileError(f"state file {path}: directory {directory} does not exist")
    if not os.access(directory, os.W_OK | os.X_OK):
        raise StateFileError(f"state file {path}: directory {directory} is not writable")
    if path.is_dir():
        raise StateFileError(f"state file {path}: is a directory")
