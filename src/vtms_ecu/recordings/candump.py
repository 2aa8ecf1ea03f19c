"""A reader of can-utils candump logs (``candump -L``) that filters IDs with numpy first.

Line format: ``(1700000000.123456) can0 123#DEADBEEF [R|T]``, extended IDs with 8 hex digits,
CAN FD as ``123##<flags><data>``, remote frames as ``123#R``. With an ID filter, the ID field of
every line is located and decoded by numpy (the ``#`` of each line and the 3 or 8 hex digits
before it); only the lines of wanted IDs, and lines whose ID field is not where it should be,
are parsed by the full regular expression. A line of an unwanted ID is skipped unparsed, as a
kernel receive filter would; a line that is not a frame at all is counted and reported.
"""

from __future__ import annotations

import re
from collections.abc import Collection, Iterator
from typing import TYPE_CHECKING, BinaryIO

import numpy as np

from .frames import Frame

if TYPE_CHECKING:
    from pathlib import Path

    from .logformats import ReadStats

NS_PER_S = 1_000_000_000
#: Lines are located and filtered in slices of about this many bytes (bounded memory).
CHUNK_BYTES = 8 << 20

#: A line longer than this is not a frame (the longest, CAN FD with 64 bytes, is ~180).
MAX_LINE_BYTES = 4096
#: Frame times are int64 nanoseconds (year 2262); a later timestamp is not a time.
MAX_T_NS = (1 << 63) - 1
#: linux/can.h: the error-frame flag of a CAN ID, and the 29 bits of an extended one.
CAN_ERR_FLAG = 0x20000000
_EXT_ID_MASK = 0x1FFFFFFF

# The channel is printable ASCII (a bit flipped into it makes the line unreadable, not text);
# the seconds have at most 19 digits (int64 ns), the fraction at most 9.
_LINE = re.compile(
    rb"[ \t]*\((\d{1,19})\.(\d{0,9})\)[ \t]+([!-~]+)[ \t]+([0-9A-Fa-f]{1,8})#(#[0-9A-Fa-f])?"
    rb"([0-9A-Fa-f]*|[Rr]\d?)(?:[ \t]+[RrTt])?[ \t]*\r?$"
)
_HEX = np.full(256, -1, np.int64)
for _i, _c in enumerate(b"0123456789abcdef"):
    _HEX[_c] = _i
    _HEX[bytes([_c]).upper()[0]] = _i


def read_candump(
    f: BinaryIO, path: Path, ids: Collection[int] | None, stats: ReadStats
) -> Iterator[Frame]:
    """Frames of a candump log read from ``f`` in slices of :data:`CHUNK_BYTES` (bounded
    memory whatever the file's size; a "line" longer than :data:`MAX_LINE_BYTES` is skipped)."""
    wanted = None if ids is None else np.fromiter(ids, np.int64)
    carry = b""
    skipping = False  # inside an over-long line: drop bytes up to its end
    line_no = 0
    for block in _blocks(f):
        if skipping:
            nl = block.find(b"\n")
            if nl < 0:
                continue
            block, skipping = block[nl + 1 :], False
            line_no += 1
        data = carry + block if carry else block
        end = data.rfind(b"\n") + 1
        carry = data[end:]
        if len(carry) > MAX_LINE_BYTES:
            _unreadable(stats, path, line_no + data.count(b"\n", 0, end) + 1, carry)
            carry, skipping = b"", True
        if end:
            yield from _chunk(data[:end], line_no, path, wanted, stats)
            line_no += data.count(b"\n", 0, end)
    if carry.strip():
        # candump ends every line: a last line without its end is a file cut while written.
        stats.skipped["unreadable line"] += 1
        stats.problem(f"{path}: the last line is incomplete (file truncated), skipped")


def _blocks(f: BinaryIO) -> Iterator[bytes]:
    """``f`` in blocks of about CHUNK_BYTES; what was read before a read error comes first."""
    parts: list[bytes] = []
    size = 0
    try:
        while True:
            part = f.read1(CHUNK_BYTES - size) if hasattr(f, "read1") else f.read(CHUNK_BYTES)
            if not part:
                break
            parts.append(part)
            size += len(part)
            if size >= CHUNK_BYTES:
                yield b"".join(parts)
                parts, size = [], 0
    finally:
        if parts:
            yield b"".join(parts)


def _unreadable(stats: ReadStats, path: Path, line_no: int, line: bytes) -> None:
    stats.skipped["unreadable line"] += 1
    if stats.skipped["unreadable line"] <= 3:
        stats.problem(f"{path}:{line_no}: not a candump frame, skipped: {line[:60]!r}")


def _chunk(
    data: bytes, line_no: int, path: Path, wanted: np.ndarray | None, stats: ReadStats
) -> Iterator[Frame]:
    """Frames of ``data``, whole lines each ending with a newline."""
    a = 0
    sub = np.frombuffer(data, np.uint8)
    ends = np.flatnonzero(sub == 10)  # index of each line's "\n"
    starts = np.concatenate(([0], ends[:-1] + 1))
    if wanted is None:
        todo = np.arange(len(starts))
    else:
        hashes = np.flatnonzero(sub == 35)
        k = np.searchsorted(hashes, starts)
        h = np.append(hashes, len(sub))[k]  # first "#" at or after the line start
        has = h < ends
        h = np.where(has, h, 9)  # any index >= 9 keeps the lookups below in range
        std_ok = has & (h - 4 >= starts) & (sub[h - 4] == 32)
        d3 = _HEX[sub[h - 3]], _HEX[sub[h - 2]], _HEX[sub[h - 1]]
        std_id = d3[0] << 8 | d3[1] << 4 | d3[2]
        std_ok &= (d3[0] >= 0) & (d3[1] >= 0) & (d3[2] >= 0)
        ext_ok = has & (h - 9 >= starts) & (sub[h - 9] == 32)
        ext_id = np.zeros(len(h), np.int64)
        for j in range(8):
            digit = _HEX[sub[h - 8 + j]]
            ext_ok &= digit >= 0
            ext_id = ext_id << 4 | np.maximum(digit, 0)
        want = (std_ok & np.isin(std_id, wanted)) | (ext_ok & np.isin(ext_id, wanted))
        odd = ~(std_ok | ext_ok)  # no ID field where candump puts it: parse in full
        todo = np.flatnonzero(want | odd)
    keep = None if wanted is None else frozenset(wanted.tolist())
    match = _LINE.match
    for i, s, e in zip(todo.tolist(), starts[todo].tolist(), ends[todo].tolist(), strict=True):
        m = match(data, a + s, a + e)
        if m is None:
            line = data[a + s : a + e]
            if line.strip():
                _unreadable(stats, path, line_no + i + 1, line)
            continue
        sec, frac, channel, can_id, fd, payload = m.groups()
        frame_id = int(can_id, 16)
        if frame_id > _EXT_ID_MASK:
            if frame_id & CAN_ERR_FLAG:  # linux/can.h: an error frame, its class in the ID
                stats.skipped["error frame"] += 1
            else:
                _unreadable(stats, path, line_no + i + 1, data[a + s : a + e])
            continue
        if keep is not None and frame_id not in keep:
            continue
        if payload[:1] in (b"R", b"r"):
            stats.skipped["remote frame"] += 1
            continue
        if len(payload) % 2 or len(payload) > 128 or (fd is None and len(payload) > 16):
            _unreadable(stats, path, line_no + i + 1, data[a + s : a + e])
            continue
        t_ns = int(sec) * NS_PER_S + int((frac + b"000000000")[:9])
        if t_ns > MAX_T_NS:
            stats.skipped["timestamp out of range"] += 1
            continue
        yield Frame(
            t_ns,
            frame_id,
            bytes.fromhex(payload.decode("ascii")),
            len(can_id) > 3,
            channel.decode("ascii"),
            fd is not None,
        )
