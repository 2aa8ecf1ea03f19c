"""CAN log files: a registry of formats by file suffix, tolerant readers, python-can writers.

Every format python-can reads is registered (:data:`LOG_FORMATS`): candump ``.log``, Vector
``.asc`` and ``.blf``, PCAN ``.trc``, python-can ``.csv``, ASAM MDF ``.mf4`` (needs the optional
``asammdf``), SQLite ``.db``; a ``.gz`` after the suffix is decompressed. ``.log`` and ``.blf``
have readers of their own that filter IDs before building anything (the kernel-filter idea
applied to files: unrelated traffic costs almost nothing); the others use python-can's readers.

Timestamps are integer nanoseconds quantised to the microsecond (the resolution of candump and
ASC; float seconds in the other formats carry a few ns of rounding that would otherwise make the
same traffic differ between formats). Readers never raise on bad content: a garbage line is
skipped and counted, a truncated or corrupt file ends with a warning naming the file and what was
read, and :func:`read_frames` goes on with the next file.
"""

from __future__ import annotations

import gzip
import io
import logging
import re
from collections import Counter
from collections.abc import Callable, Collection, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType

from vtms_ecu.errors import DataError
from vtms_ecu.extras import require

from . import blf
from .candump import read_candump
from .frames import Frame

__all__ = ["LOG_FORMATS", "LogFormat", "ReadStats", "log_format", "read_frames", "write_log"]

_log = logging.getLogger(__name__)
NS_PER_S = 1_000_000_000
#: A pause between two frames longer than this is reported as a gap.
GAP_WARN_S = 1.0


@dataclass
class ReadStats:
    """What reading saw, per cause; filled while the frames are iterated."""

    files: int = 0
    frames: int = 0  # frames yielded (after the ID filter)
    skipped: Counter[str] = field(default_factory=Counter)  # cause -> count
    gaps: list[tuple[float, float]] = field(default_factory=list)  # (at time_s, gap_s)
    problems: list[str] = field(default_factory=list)  # one line per file problem

    def problem(self, text: str) -> None:
        self.problems.append(text)
        _log.warning("%s", text)


Reader = Callable[[Path, "Collection[int] | None", ReadStats], Iterator[Frame]]


@dataclass(frozen=True)
class LogFormat:
    suffix: str
    description: str
    read: Reader
    #: The install extra this format needs (``.mf4``: asammdf), None for the core install.
    extra: str | None = None

    def require(self, purpose: str) -> None:
        """MissingExtraError naming the extra when this format's optional module is missing."""
        if self.extra is not None:
            require(self.extra, purpose)


def _can() -> ModuleType:
    """python-can, imported on first use: the CLI's help never pays for it (nor for asammdf,
    which python-can imports when installed, and pandas with it)."""
    import can

    return can


def _open_text(path: Path) -> io.TextIOBase:
    if path.suffix.lower() == ".gz":
        return gzip.open(path, "rt", encoding="utf-8", errors="replace")  # type: ignore[return-value]
    return open(path, encoding="utf-8", errors="replace", newline=None)


def _read_bytes(path: Path) -> bytes:
    if path.suffix.lower() == ".gz":
        with gzip.open(path, "rb") as f:
            try:
                return f.read()
            except (EOFError, OSError) as exc:
                raise DataError(f"{path}: truncated compressed file ({exc})") from exc
    return path.read_bytes()


# --- candump .log: see candump.py ----------------------------------------------------------
def _read_candump(path: Path, ids: Collection[int] | None, stats: ReadStats) -> Iterator[Frame]:
    try:
        data = _read_bytes(path)
    except DataError as exc:
        stats.problem(str(exc))
        return
    yield from read_candump(data, path, ids, stats)


def _read_blf(path: Path, ids: Collection[int] | None, stats: ReadStats) -> Iterator[Frame]:
    try:
        data = _read_bytes(path)
    except DataError as exc:
        stats.problem(str(exc))
        return
    yield from blf.read_blf(data, str(path), None if ids is None else frozenset(ids), stats)


# --- python-can readers ------------------------------------------------------------------------
_CSV_LINE = re.compile(r"^\d+(\.\d*)?,(0x)?[0-9A-Fa-f]+,[01],[01],[01],\d+,[A-Za-z0-9+/=]*$")


class _CheckedLines:
    """Lines of a text file, garbage lines dropped and counted (python-can's CSV reader raises)."""

    def __init__(self, f: io.TextIOBase, path: Path, stats: ReadStats, header: bool) -> None:
        self._f, self._path, self._stats, self._header = f, path, stats, header
        self._lines = self._checked()

    def __iter__(self) -> Iterator[str]:
        return self._lines

    def __next__(self) -> str:
        return next(self._lines)

    def _checked(self) -> Iterator[str]:
        for n, line in enumerate(self._f, 1):
            text = line.strip()
            if (n == 1 and self._header) or _CSV_LINE.match(text):
                yield text
            elif text:
                self._stats.skipped["unreadable line"] += 1
                if self._stats.skipped["unreadable line"] <= 3:
                    self._stats.problem(f"{self._path}:{n}: not a frame, skipped: {text[:60]!r}")

    def close(self) -> None:
        self._f.close()


def _python_can_reader(reader_name: str, text: bool, checked: bool = False) -> Reader:
    def read(path: Path, ids: Collection[int] | None, stats: ReadStats) -> Iterator[Frame]:
        wanted = None if ids is None else frozenset(ids)
        reader_class = getattr(_can(), reader_name)
        try:
            if text:
                source: object = _open_text(path)
                if checked:
                    source = _CheckedLines(source, path, stats, header=True)  # type: ignore[arg-type]
            elif path.suffix.lower() == ".gz":
                source = io.BytesIO(_read_bytes(path))
            else:
                source = path
            reader = reader_class(source)
        except Exception as exc:  # python-can raises many types for a bad file
            stats.problem(f"{path}: cannot be read as {path.suffix} ({exc})")
            return
        n = 0
        try:
            with reader:
                for msg in reader:
                    n += 1
                    if msg.is_error_frame:
                        stats.skipped["error frame"] += 1
                        continue
                    if msg.is_remote_frame:
                        stats.skipped["remote frame"] += 1
                        continue
                    if wanted is not None and msg.arbitration_id not in wanted:
                        continue
                    yield Frame(
                        round(msg.timestamp * 1e6) * 1000,  # to the microsecond, see above
                        msg.arbitration_id,
                        bytes(msg.data),
                        msg.is_extended_id,
                        msg.channel,
                    )
        except Exception as exc:  # truncated or corrupt: keep what was read
            stats.problem(f"{path}: unreadable after {n} frames, rest skipped ({exc!r})")

    return read


def _mf4_reader() -> Reader:
    return _python_can_reader("MF4Reader", text=False)


#: File suffix -> format. The CLI and :func:`read_frames` pick the reader by suffix.
LOG_FORMATS: dict[str, LogFormat] = {
    ".log": LogFormat(".log", "candump -L log (can-utils)", _read_candump),
    ".blf": LogFormat(".blf", "Vector binary logging format", _read_blf),
    ".asc": LogFormat(".asc", "Vector ASCII", _python_can_reader("ASCReader", text=True)),
    ".trc": LogFormat(".trc", "PCAN-View trace", _python_can_reader("TRCReader", text=True)),
    ".csv": LogFormat(
        ".csv", "python-can CSV", _python_can_reader("CSVReader", text=True, checked=True)
    ),
    ".mf4": LogFormat(".mf4", "ASAM MDF 4 (needs asammdf)", _mf4_reader(), extra="mf4"),
    ".db": LogFormat(".db", "python-can SQLite", _python_can_reader("SqliteReader", text=False)),
}


def log_format(path: str | Path) -> LogFormat:
    """The format of ``path`` by its suffix (``.gz`` after it allowed); DataError if unknown."""
    p = Path(path)
    suffixes = [s.lower() for s in p.suffixes]
    suffix = suffixes[-2] if len(suffixes) >= 2 and suffixes[-1] == ".gz" else p.suffix.lower()
    try:
        return LOG_FORMATS[suffix]
    except KeyError:
        raise DataError(
            f"{p}: unknown log format {suffix or '(no suffix)'!r} "
            f"(known: {', '.join(sorted(LOG_FORMATS))})"
        ) from None


def read_frames(
    paths: Iterable[str | Path],
    ids: Collection[int] | None = None,
    stats: ReadStats | None = None,
) -> Iterator[Frame]:
    """Frames of several logs in sequence, only ``ids`` if given, time never going backwards.

    A frame older than the one before is dropped and counted (``timestamp backwards``); a file
    that starts before the previous one ended is shifted to follow it (reported). Gaps longer
    than :data:`GAP_WARN_S` are recorded in ``stats.gaps``. Unknown or missing files raise
    DataError before any frame is read.
    """
    stats = stats if stats is not None else ReadStats()
    files = [Path(p) for p in paths]
    formats = [log_format(p) for p in files]
    for p, fmt in zip(files, formats, strict=True):
        if not p.is_file():
            raise DataError(f"{p}: no such log file")
        fmt.require(f"reading {p}")
    last_ns: int | None = None
    gap_ns = int(GAP_WARN_S * NS_PER_S)
    for path, fmt in zip(files, formats, strict=True):
        stats.files += 1
        shift = 0
        first = True
        backwards = 0
        for frame in fmt.read(path, ids, stats):
            t = frame.t_ns + shift
            if first:
                first = False
                if last_ns is not None and t < last_ns:
                    shift = last_ns - frame.t_ns
                    t = last_ns
                    stats.problem(
                        f"{path}: starts {(last_ns - frame.t_ns) / NS_PER_S:.3f} s before the "
                        "previous log ended; shifted to follow it"
                    )
            if last_ns is not None:
                if t < last_ns:
                    backwards += 1
                    stats.skipped["timestamp backwards"] += 1
                    continue
                if t - last_ns > gap_ns:
                    stats.gaps.append((last_ns / NS_PER_S, (t - last_ns) / NS_PER_S))
            last_ns = t
            stats.frames += 1
            yield frame if shift == 0 else frame._replace(t_ns=t)
        if backwards:
            stats.problem(f"{path}: {backwards} frame(s) with a timestamp going backwards dropped")


def write_log(path: str | Path, frames: Iterable[Frame], channel: int | str = 0) -> int:
    """Write frames with python-can's writer for the suffix of ``path``; the frame count."""
    p = Path(path)
    fmt = log_format(p)  # unknown suffix: DataError before a file is created
    if fmt.suffix == ".db":
        # python-can's SqliteWriter writes from a thread and lost most frames of a fast burst.
        raise DataError(f"{p}: writing .db logs is not supported (reading is)")
    fmt.require(f"writing {p}")
    can = _can()
    n = 0
    try:
        with can.Logger(str(p)) as writer:
            for f in frames:
                writer.on_message_received(
                    can.Message(
                        timestamp=f.t_ns / NS_PER_S,
                        arbitration_id=f.arbitration_id,
                        is_extended_id=f.is_extended,
                        data=f.data,
                        channel=channel if f.channel is None else f.channel,
                    )
                )
                n += 1
    except (OSError, NotImplementedError, ValueError) as exc:
        raise DataError(f"{p}: cannot write the log ({exc})") from exc
    return n
