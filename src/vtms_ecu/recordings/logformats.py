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
read, and :func:`read_frames` goes on with the next file. Files are opened through
:mod:`vtms_ecu.safeio` (regular files only, gzip inflated as a bounded stream); a time that is
not finite or beyond int64 nanoseconds is skipped and counted.

A timestamp that leaves the timeline (backwards, or ahead by more than ``max_gap_s``) is judged
by the :data:`LOOKAHEAD` frames after it (:class:`Timeline`): when they carry on from the
frames before it, it was one bad timestamp (dropped, counted as ``timestamp backwards`` or
``timestamp leap``); when they carry on from it, the recording has a discontinuity there (a
pause, or its clock was reset), reported in ``ReadStats.discontinuities`` with its position.
"""

from __future__ import annotations

import contextlib
import gc
import io
import logging
import math
import os
import re
import stat
import sys
from collections import Counter, deque
from collections.abc import Callable, Collection, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from vtms_ecu.errors import DataError
from vtms_ecu.extras import require
from vtms_ecu.safeio import file_kind, open_log, open_text_log

from . import blf
from .candump import MAX_T_NS, read_candump
from .frames import Frame, skipped_message

__all__ = [
    "GAP_LIMIT_S",
    "LOG_FORMATS",
    "Discontinuity",
    "LogFormat",
    "ReadStats",
    "Timeline",
    "continues_from",
    "log_format",
    "read_frames",
    "write_log",
]

_log = logging.getLogger(__name__)
NS_PER_S = 1_000_000_000
#: A pause between two frames longer than this is reported as a gap.
GAP_WARN_S = 1.0
#: A step in time longer than this is a discontinuity (or one bad timestamp): default of
#: ``max_gap_s``. Every input message has a cycle time of 100 ms or less: 10 s without a frame
#: is not traffic any more.
GAP_LIMIT_S = 10.0
#: How many frames after a suspect timestamp decide whether it is bad or a discontinuity.
LOOKAHEAD = 4
#: A binary log read through gzip by python-can's readers is inflated in memory up to this.
MAX_INFLATED_BINARY_BYTES = 1 << 30


@dataclass(frozen=True)
class Discontinuity:
    """Where the time of a recording jumps: ``index`` frames were yielded before it."""

    index: int
    at_ns: int  # time of the last frame before it
    gap_s: float | None  # the pause; None: the clock was reset (pause unknown)
    path: str

    @property
    def at_s(self) -> float:
        return self.at_ns / NS_PER_S

    @property
    def kind(self) -> str:
        return "reset" if self.gap_s is None else "gap"

    def describe(self) -> str:
        what = "clock reset" if self.gap_s is None else f"pause of {self.gap_s:.6g} s"
        return f"{self.path}: {what} after frame {self.index} (t = {self.at_s:.6f} s)"


@dataclass
class ReadStats:
    """What reading saw, per cause; filled while the frames are iterated."""

    files: int = 0
    frames: int = 0  # frames yielded (after the ID filter)
    skipped: Counter[str] = field(default_factory=Counter)  # cause -> count
    gaps: list[tuple[float, float]] = field(default_factory=list)  # (at time_s, gap_s)
    discontinuities: list[Discontinuity] = field(default_factory=list)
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
    return open_text_log(path)


# --- candump .log: see candump.py ----------------------------------------------------------
def _read_candump(path: Path, ids: Collection[int] | None, stats: ReadStats) -> Iterator[Frame]:
    with _problem_on_os_error(path, stats), open_log(path) as f:
        yield from read_candump(f, path, ids, stats)


def _read_blf(path: Path, ids: Collection[int] | None, stats: ReadStats) -> Iterator[Frame]:
    wanted = None if ids is None else frozenset(ids)
    with _problem_on_os_error(path, stats), open_log(path) as f:
        yield from blf.read_blf(f, str(path), wanted, stats)


@contextlib.contextmanager
def _problem_on_os_error(path: Path, stats: ReadStats) -> Iterator[None]:
    """An unreadable, truncated or over-inflating file ends with a problem line, not a raise."""
    try:
        yield
    except OSError as exc:
        stats.problem(f"{path}: {exc.strerror or exc}; rest of the file skipped")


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


def _source(path: Path, text: bool, checked: bool, by_name: bool, stats: ReadStats) -> object:
    """What a python-can reader reads: text lines, a bounded in-memory copy of an inflated
    binary log, the open regular file, or (``by_name``: SQLite) its path."""
    if text:
        source: object = _open_text(path)
        if checked:
            source = _CheckedLines(source, path, stats, header=True)  # type: ignore[arg-type]
        return source
    if path.suffix.lower() == ".gz":
        with open_log(path) as f:
            data = f.read(MAX_INFLATED_BINARY_BYTES + 1)
        if len(data) > MAX_INFLATED_BINARY_BYTES:
            raise OSError(f"inflates to more than {MAX_INFLATED_BINARY_BYTES} bytes")
        return io.BytesIO(data)
    f = open_log(path)  # a regular file
    if by_name:
        f.close()
        return path
    return f


def _python_can_reader(
    reader_name: str, text: bool, checked: bool = False, by_name: bool = False
) -> Reader:
    def read(path: Path, ids: Collection[int] | None, stats: ReadStats) -> Iterator[Frame]:
        wanted = None if ids is None else frozenset(ids)
        reader_class = getattr(_can(), reader_name)
        with _quiet_destructors():
            source = None
            try:
                source = _source(path, text, checked, by_name, stats)
                reader = reader_class(source)
            except Exception as exc:  # python-can raises many types for a bad file
                stats.problem(f"{path}: cannot be read as {path.suffix} ({exc})")
                reader = None
                close = getattr(source, "close", None)
                if close is not None:
                    close()
            if reader is None:
                gc.collect()  # a half-built reader in a reference cycle goes now, quietly
        if reader is None:
            return
        n = 0
        try:
            with reader:
                for msg in reader:
                    n += 1
                    if skipped_message(msg, wanted, stats.skipped):
                        continue
                    t_s = msg.timestamp
                    if not (math.isfinite(t_s) and 0 <= t_s <= _MAX_T_S):
                        stats.skipped["timestamp out of range"] += 1
                        continue
                    yield Frame(
                        round(t_s * 1e6) * 1000,  # to the microsecond, see above
                        msg.arbitration_id,
                        bytes(msg.data),
                        msg.is_extended_id,
                        msg.channel,
                        msg.is_fd,
                    )
        except Exception as exc:  # truncated or corrupt: keep what was read
            stats.problem(f"{path}: unreadable after {n} frames, rest skipped ({exc!r})")

    return read


_MAX_T_S = MAX_T_NS // NS_PER_S - 1


@contextlib.contextmanager
def _quiet_destructors() -> Iterator[None]:
    """Swallow the exceptions that destructors of asammdf's objects raise when a truncated
    file made their constructor fail half-way (``MDF4.__del__``: no attribute ``_file``);
    every other unraisable exception goes to the hook as before."""
    previous = sys.unraisablehook

    def hook(unraisable: Any) -> None:
        obj = unraisable.object
        module = getattr(obj, "__module__", "") or ""
        if module.startswith("asammdf") and isinstance(unraisable.exc_value, AttributeError):
            _log.debug("suppressed from %r: %s", obj, unraisable.exc_value)
            return
        previous(unraisable)

    sys.unraisablehook = hook
    try:
        yield
    finally:
        sys.unraisablehook = previous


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
    ".db": LogFormat(
        ".db", "python-can SQLite", _python_can_reader("SqliteReader", text=False, by_name=True)
    ),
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


def continues_from(suspect: float, last: float, after: Iterable[float], limit: float) -> bool:
    """Whether the times ``after`` a suspect time carry on from it rather than from ``last``
    (more of them within ``limit`` after the suspect than within ``limit`` after ``last``):
    then the suspect begins a discontinuity, else it is one bad time."""
    times = list(after)
    old = sum(last <= t <= last + limit for t in times)
    new = sum(suspect <= t <= suspect + limit for t in times)
    return new > old


class Timeline:
    """Time checks of one stream of frames (see the module docstring).

    ``push`` takes each frame and yields those accepted so far, ``finish`` the rest. A frame
    outside ``[last, last + limit]`` is held with the :data:`LOOKAHEAD` frames after it;
    when more of them lie within ``limit`` after it than within ``limit`` after ``last``, the
    timeline continues from it (a pause: kept; a reset backwards: it and all later frames
    are shifted to follow ``last`` after a pause just over ``limit``, so that a consumer sees
    the discontinuity as a pause too); otherwise it is dropped and counted.
    """

    def __init__(self, stats: ReadStats, path: str, limit_ns: int, last_ns: int | None) -> None:
        self._stats, self._path, self._limit = stats, path, limit_ns
        self.last_ns = last_ns
        self.shift_ns = 0
        self._suspect: Frame | None = None
        self._after: deque[Frame] = deque()
        self.dropped: Counter[str] = Counter()

    def push(self, frame: Frame) -> Iterator[Frame]:
        if self._suspect is not None:
            self._after.append(frame)
            if len(self._after) >= LOOKAHEAD:
                yield from self._decide()
            return
        t = frame.t_ns + self.shift_ns
        last = self.last_ns
        if last is None or last <= t <= last + self._limit:
            yield from self._accept(frame, t)
        else:
            self._suspect = frame

    def finish(self) -> Iterator[Frame]:
        while self._suspect is not None:
            yield from self._decide()

    def _accept(self, frame: Frame, t: int) -> Iterator[Frame]:
        last = self.last_ns
        if last is not None and t - last > GAP_WARN_S * NS_PER_S:
            self._stats.gaps.append((last / NS_PER_S, (t - last) / NS_PER_S))
        self.last_ns = t
        self._stats.frames += 1
        yield frame if t == frame.t_ns else frame._replace(t_ns=t)

    def _decide(self) -> Iterator[Frame]:
        suspect, after = self._suspect, list(self._after)
        assert suspect is not None and self.last_ns is not None
        self._suspect, self._after = None, deque()
        last, limit = self.last_ns, self._limit
        s = suspect.t_ns + self.shift_ns
        stats = self._stats
        if continues_from(s, last, [f.t_ns + self.shift_ns for f in after], limit):
            if s > last:
                gap = (s - last) / NS_PER_S
            else:  # the clock was reset: follow the frames before, after a pause over the limit
                self.shift_ns += last - s + limit + 1000
                s = suspect.t_ns + self.shift_ns
                gap = None
            stats.discontinuities.append(Discontinuity(stats.frames, last, gap, self._path))
            yield from self._accept(suspect, s)
        else:
            cause = "timestamp leap" if s > last else "timestamp backwards"
            stats.skipped[cause] += 1
            self.dropped[cause] += 1
        for frame in after:
            yield from self.push(frame)


def read_frames(
    paths: Iterable[str | Path],
    ids: Collection[int] | None = None,
    stats: ReadStats | None = None,
    max_gap_s: float = GAP_LIMIT_S,
) -> Iterator[Frame]:
    """Frames of several logs in sequence, only ``ids`` if given, time never going backwards.

    Timestamps are checked by a :class:`Timeline` with ``max_gap_s`` as its limit: a bad one
    is dropped and counted (``timestamp backwards``, ``timestamp leap``), a discontinuity is
    kept and reported in ``stats.discontinuities``. A file that starts before the previous one
    ended is shifted to follow it (reported). Gaps longer than :data:`GAP_WARN_S` are
    recorded in ``stats.gaps``. Unknown, missing or irregular files (FIFO, device) raise
    DataError before any frame is read.
    """
    if not (math.isfinite(max_gap_s) and max_gap_s > 0):
        raise ValueError(f"max_gap_s must be a positive number of seconds, got {max_gap_s!r}")
    stats = stats if stats is not None else ReadStats()
    files = [Path(p) for p in paths]
    formats = [log_format(p) for p in files]
    for p, fmt in zip(files, formats, strict=True):
        _check_regular(p)
        fmt.require(f"reading {p}")
    last_ns: int | None = None
    limit_ns = round(max_gap_s * NS_PER_S)
    for path, fmt in zip(files, formats, strict=True):
        stats.files += 1
        timeline = Timeline(stats, str(path), limit_ns, last_ns)
        first = True
        for frame in fmt.read(path, ids, stats):
            if first:
                first = False
                if last_ns is not None and frame.t_ns < last_ns:
                    timeline.shift_ns = last_ns - frame.t_ns
                    stats.problem(
                        f"{path}: starts {(last_ns - frame.t_ns) / NS_PER_S:.3f} s before the "
                        "previous log ended; shifted to follow it"
                    )
            yield from timeline.push(frame)
        yield from timeline.finish()
        last_ns = timeline.last_ns
        for cause, n in sorted(timeline.dropped.items()):
            stats.problem(f"{path}: {n} frame(s) dropped ({cause})")
        for d in stats.discontinuities:
            if d.path == str(path):
                stats.problem(d.describe())


def _check_regular(path: Path) -> None:
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise DataError(f"{path}: no such log file") from None
    except OSError as exc:
        raise DataError(f"{path}: cannot read ({exc.strerror or exc})") from None
    if not stat.S_ISREG(mode):
        raise DataError(f"{path}: is {file_kind(mode)}, not a log file")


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
