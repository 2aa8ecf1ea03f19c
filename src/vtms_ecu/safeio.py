"""Bounded reading of files that come from outside: regular files only, sizes checked first.

Every reader of a log, table, state or vehicle file opens it here. :func:`open_regular` opens
without blocking (``O_NONBLOCK``: a FIFO with no writer does not hang the open) and checks what
the descriptor is before a byte is read: a FIFO, a device (``/dev/zero``), a socket or a
directory, also behind a symlink, is :class:`NotRegularFileError`; a file above a size limit is
:class:`FileTooLargeError`. :func:`open_log` adds streaming gzip decompression with a limit on
what comes out (:class:`InflateLimitError`), so that a compression bomb costs neither memory nor
more than a bounded time. All three are ``OSError`` subclasses: code that handles an unreadable
file handles them too.
"""

from __future__ import annotations

import errno
import gzip
import io
import os
import stat
import zlib
from pathlib import Path
from typing import BinaryIO

__all__ = [
    "INFLATE_FLOOR_BYTES",
    "MAX_CONFIG_BYTES",
    "MAX_INFLATE_RATIO",
    "MAX_TEXT_LINE",
    "FileTooLargeError",
    "InflateLimitError",
    "NotRegularFileError",
    "file_kind",
    "inflate_limit",
    "open_log",
    "open_regular",
    "open_text_log",
    "read_regular",
]

#: A compressed log may inflate to this many times its size on disk (text CAN logs compress
#: 5-15:1, BLF containers hold zlib data that does not compress again) ...
MAX_INFLATE_RATIO = 50
#: ... or to this, whichever is larger (a small file of a very regular bus).
INFLATE_FLOOR_BYTES = 64 << 20
#: A configuration or vehicle file is a few kB: only a regular file up to this is read.
MAX_CONFIG_BYTES = 1 << 20
#: Text logs are read in lines of at most this many characters (the longest real line, a CAN
#: FD frame in ASC, has about 250): a "line" of a gigabyte is read in pieces.
MAX_TEXT_LINE = 1 << 16

_KINDS = (
    (stat.S_ISFIFO, "a FIFO"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
    (stat.S_ISDIR, "a directory"),
)


class NotRegularFileError(OSError):
    """The path is (or points to) a FIFO, device, socket or directory."""


class FileTooLargeError(OSError):
    """The file is larger than its reader accepts."""


class InflateLimitError(OSError):
    """A compressed file inflates to more than its limit (a compression bomb)."""


def file_kind(mode: int) -> str:
    """'a regular file', 'a FIFO', 'a character device', ... for an ``st_mode``."""
    if stat.S_ISREG(mode):
        return "a regular file"
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def open_regular(path: str | Path, max_bytes: int | None = None) -> BinaryIO:
    """Open a regular file for binary reading; the checks of the module docstring first."""
    p = str(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except IsADirectoryError:
        raise NotRegularFileError(errno.EISDIR, "is a directory, not a regular file", p) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = file_kind(st.st_mode)
            raise NotRegularFileError(errno.EINVAL, f"is {kind}, not a regular file", p)
        if max_bytes is not None and st.st_size > max_bytes:
            raise FileTooLargeError(
                errno.EFBIG, f"{st.st_size} bytes, more than the {max_bytes} accepted", p
            )
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def read_regular(path: str | Path, max_bytes: int) -> bytes:
    """The whole of a regular file of at most ``max_bytes`` (also if it grows while read)."""
    with open_regular(path, max_bytes) as f:
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise FileTooLargeError(errno.EFBIG, f"more than the {max_bytes} bytes accepted", str(path))
    return data


class _Limited(io.RawIOBase):
    """A decompressing stream that raises InflateLimitError past ``limit`` bytes out."""

    def __init__(self, inner: BinaryIO, raw: BinaryIO, limit: int, name: str) -> None:
        self._inner, self._raw, self._limit, self._name, self._out = inner, raw, limit, name, 0

    def readable(self) -> bool:
        return True

    def readinto(self, b: bytearray | memoryview) -> int:  # type: ignore[override]
        try:
            # read1: one step of the inflater, so that what precedes a truncation is returned
            data = self._inner.read1(len(b))  # type: ignore[attr-defined]
        except EOFError as exc:  # gzip: the stream ends inside a member
            raise OSError(errno.EIO, f"truncated compressed file ({exc})", self._name) from exc
        except zlib.error as exc:
            raise OSError(errno.EIO, f"corrupt compressed data ({exc})", self._name) from exc
        n = len(data)
        b[:n] = data
        self._out += n
        if self._out > self._limit:
            raise InflateLimitError(
                errno.EFBIG,
                f"inflates to more than {self._limit} bytes "
                f"(over {MAX_INFLATE_RATIO}:1; a compression bomb?)",
                self._name,
            )
        return n

    def close(self) -> None:
        try:
            self._inner.close()
        finally:
            self._raw.close()
            super().close()


def inflate_limit(compressed_bytes: int) -> int:
    """The most a compressed file of this size may inflate to."""
    return max(INFLATE_FLOOR_BYTES, MAX_INFLATE_RATIO * compressed_bytes)


class _BoundedLines(io.TextIOWrapper):
    """Text whose iteration yields lines of at most MAX_TEXT_LINE characters."""

    def __next__(self) -> str:
        line = self.readline(MAX_TEXT_LINE)
        if not line:
            raise StopIteration
        return line


def open_text_log(path: str | Path) -> io.TextIOWrapper:
    """:func:`open_log` as UTF-8 text (undecodable bytes replaced), lines bounded."""
    return _BoundedLines(open_log(path), encoding="utf-8", errors="replace", newline=None)


def open_log(path: str | Path) -> BinaryIO:
    """A log for binary reading: a regular file, gzip (``.gz``) inflated as a bounded stream."""
    f = open_regular(path)
    if Path(path).suffix.lower() != ".gz":
        return f
    size = os.fstat(f.fileno()).st_size
    inner = gzip.GzipFile(fileobj=f, mode="rb")
    limited = _Limited(inner, f, inflate_limit(size), str(path))  # type: ignore[arg-type]
    return io.BufferedReader(limited, 1 << 20)
