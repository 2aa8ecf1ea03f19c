"""A fast reader of Vector BLF files that filters frame IDs before building any object.

The layout follows python-can's ``can.io.blf`` (file header, log containers holding ``LOBJ``
objects). This reader decodes classic CAN frames (object types 1 and 86) itself; every other
object (CAN FD 100/101, error frames, markers) and every container of a compression method
other than none or zlib goes to python-can's :class:`can.BLFReader`, in file order, so that
nothing it can read is dropped. An object of an unwanted ID costs two ``struct.unpack_from``
calls. Timestamps are exact integer nanoseconds.

The file is read as a stream, one top-level object at a time: an object may not exceed
:data:`MAX_OBJECT_BYTES` nor a container declare more than :data:`MAX_CONTAINER_BYTES`
uncompressed (real ones hold about 128 KiB), so memory is bounded whatever a header says.
"""

from __future__ import annotations

import datetime
import io
import math
import struct
import zlib
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, BinaryIO

import numpy as np

from .frames import Frame, skipped_message

if TYPE_CHECKING:
    from .logformats import ReadStats

NS_PER_S = 1_000_000_000
_FILE_HEADER = struct.Struct("<4sLBBBBBBBBQQLL8H8H")
_OBJ_BASE = struct.Struct("<4sHHLL")  # signature, header size, header version, size, type
_SIZE_TYPE = struct.Struct("<LL")
_V1_FLAGS_TS = struct.Struct("<L4xQ")  # flags, client index, object version, timestamp
_V2_FLAGS_TS = struct.Struct("<L4xQ")  # flags, status, pad, object version, timestamp
_CONTAINER = struct.Struct("<H6xL4x")  # compression method, uncompressed size
_U32 = struct.Struct("<L")
_CAN_MSG = struct.Struct("<HBBL8s")  # channel, flags, dlc, id, data

CAN_MESSAGE, LOG_CONTAINER, CAN_MESSAGE2 = 1, 10, 86
_CAN_TYPES = (CAN_MESSAGE, CAN_MESSAGE2)
_NO_COMPRESSION, _ZLIB = 0, 2
#: Bounds on what a header may make this reader allocate (see the module docstring).
MAX_OBJECT_BYTES = 64 << 20
MAX_CONTAINER_BYTES = 64 << 20
_MAX_HEADER_BYTES = 1 << 16
#: Frame times are int64 nanoseconds (year 2262).
MAX_T_NS = (1 << 63) - 1
_MAX_OFFSET_S = MAX_T_NS / NS_PER_S
# The fast path computes times in int64: the high word of a timestamp must stay below this
# (2**49 ticks of 10 us is 178 years).
_FAST_HIGH_LIMIT = 1 << 17
_EXT = 0x80000000
_REMOTE = 0x80
_TEN_MICS = 1


def _us(t_ns: int) -> int:
    """Nanoseconds rounded to the microsecond, as all log readers do (see logformats)."""
    return (t_ns + 500) // 1000 * 1000


def _start_ns(systemtime: tuple[int, ...]) -> int:
    y, mo, _wd, d, h, mi, s, ms = systemtime
    try:
        t = datetime.datetime(y, mo, d, h, mi, s, ms * 1000, tzinfo=datetime.timezone.utc)
    except ValueError:
        return 0  # python-can writes zeros when the log did not start at a Unix time
    return int(t.timestamp()) * NS_PER_S + ms * 1_000_000


def read_blf(
    f: BinaryIO, name: str, ids: frozenset[int] | None, stats: ReadStats
) -> Iterator[Frame]:
    """Frames of the BLF file open as ``f`` (binary, read sequentially)."""
    head = f.read(_FILE_HEADER.size)
    if len(head) < _FILE_HEADER.size or head[:4] != b"LOGG":
        stats.problem(f"{name}: not a BLF file (no LOGG header)")
        return
    header = _FILE_HEADER.unpack_from(head, 0)
    if not _FILE_HEADER.size <= header[1] <= _MAX_HEADER_BYTES:
        stats.problem(f"{name}: not a BLF file (header of {header[1]} bytes)")
        return
    file_header = head + f.read(header[1] - _FILE_HEADER.size)
    start_ns = _start_ns(header[14:22])
    handoff = _PythonCan(file_header, start_ns, ids, stats)
    pos = len(file_header)
    pending = b""  # bytes read ahead while looking for a signature

    def read(n: int) -> bytes:
        nonlocal pending
        if pending:
            out, pending = pending[:n], pending[n:]
            return out + f.read(n - len(out)) if len(out) < n else out
        return f.read(n)

    tail = b""
    while True:
        base = read(_OBJ_BASE.size)
        if len(base) < _OBJ_BASE.size:
            if base.strip(b"\x00"):
                stats.problem(f"{name}: truncated at byte {pos}, rest of the file skipped")
            break
        sig, _hsize, _hver, obj_size, obj_type = _OBJ_BASE.unpack(base)
        if sig != b"LOBJ":
            window = base + read(8)
            found = window.find(b"LOBJ", 1, 12)
            if found < 0:
                stats.problem(f"{name}: corrupt at byte {pos}, rest of the file skipped")
                return
            pending = window[found:] + pending
            pos += found
            continue
        if not _OBJ_BASE.size <= obj_size <= MAX_OBJECT_BYTES:
            stats.problem(
                f"{name}: object of {obj_size} bytes at byte {pos} (corrupt), rest skipped"
            )
            break
        body = read(obj_size - _OBJ_BASE.size)
        if len(body) < obj_size - _OBJ_BASE.size:
            stats.problem(f"{name}: truncated at byte {pos}, rest of the file skipped")
            break
        read(obj_size % 4)  # objects are padded to 4 bytes
        at, pos = pos, pos + obj_size + obj_size % 4
        if obj_type != LOG_CONTAINER:
            stats.skipped["BLF object outside a container"] += 1
            continue
        if len(body) < _CONTAINER.size:
            stats.skipped["corrupt object"] += 1
            continue
        method, size = _CONTAINER.unpack_from(body, 0)
        raw = body[_CONTAINER.size :]
        if method == _NO_COMPRESSION:
            payload = raw
        elif method == _ZLIB:
            payload = _inflate(raw, size, name, at, stats)
            if payload is None:
                tail = b""
                continue
        else:  # python-can decides what it can do with it
            yield from handoff.container(base + body, method)
            tail = b""
            continue
        buf = tail + payload if tail else payload
        rest = yield from _objects_fast(buf, start_ns, ids, stats, handoff)
        tail = buf[rest:]
        if len(tail) > MAX_OBJECT_BYTES:
            stats.problem(f"{name}: an object runs on past {MAX_OBJECT_BYTES} bytes; dropped")
            tail = b""
    if tail.strip(b"\x00"):
        stats.problem(f"{name}: ends inside an object, {len(tail)} bytes skipped")


def _inflate(raw: bytes, size: int, name: str, at: int, stats: ReadStats) -> bytes | None:
    """A zlib container's objects, at most its declared (and bounded) size; None if unusable."""
    if size > MAX_CONTAINER_BYTES:
        stats.problem(
            f"{name}: container at byte {at} declares {size} bytes uncompressed "
            f"(at most {MAX_CONTAINER_BYTES} accepted); skipped"
        )
        return None
    if size == 0:
        return b""
    inflater = zlib.decompressobj()
    try:
        payload = inflater.decompress(raw, size)
    except zlib.error as exc:
        stats.problem(f"{name}: corrupt container at byte {at} ({exc}); skipped")
        return None
    if inflater.unconsumed_tail:
        stats.skipped["container larger than declared"] += 1
    return payload


class _PythonCan:
    """Objects this reader does not decode, read by python-can's :class:`can.BLFReader` from a
    file of the original header and one container holding them."""

    def __init__(
        self, file_header: bytes, start_ns: int, ids: frozenset[int] | None, stats: ReadStats
    ) -> None:
        self._header, self._start_ns, self._ids, self._stats = file_header, start_ns, ids, stats

    def objects(self, data: bytes, count: int) -> Iterator[Frame]:
        """``count`` whole objects (``data``) of types other than 1 and 86."""
        size = _OBJ_BASE.size + _CONTAINER.size + len(data)
        container = (
            _OBJ_BASE.pack(b"LOBJ", _OBJ_BASE.size, 1, size, LOG_CONTAINER)
            + _CONTAINER.pack(_NO_COMPRESSION, len(data))
            + data
            + bytes(size % 4)
        )
        n = yield from self._read(container)
        if n < count:
            self._stats.skipped["BLF object not a frame"] += count - n

    def container(self, container: bytes, method: int) -> Iterator[Frame]:
        """A whole container of a compression method this reader does not inflate."""
        n = yield from self._read(container)
        if n == 0:
            self._stats.skipped[f"BLF container method {method}"] += 1
            if self._stats.skipped[f"BLF container method {method}"] == 1:
                self._stats.problem(f"BLF containers of compression method {method} skipped")

    def _read(self, container: bytes) -> Iterator[Frame]:
        stats, ids = self._stats, self._ids
        n = 0
        try:
            import can  # on first use: the CLI's help never pays for python-can

            reader = can.BLFReader(io.BytesIO(self._header + container))
            origin = reader.start_timestamp
            for msg in reader:
                n += 1
                if skipped_message(msg, ids, stats.skipped):
                    continue
                offset_s = msg.timestamp - origin
                if not (math.isfinite(offset_s) and 0 <= offset_s < _MAX_OFFSET_S):
                    stats.skipped["timestamp out of range"] += 1
                    continue
                t_ns = self._start_ns + round(offset_s * 1e6) * 1000
                if t_ns > MAX_T_NS:
                    stats.skipped["timestamp out of range"] += 1
                    continue
                yield Frame(
                    t_ns,
                    msg.arbitration_id,
                    bytes(msg.data),
                    msg.is_extended_id,
                    msg.channel,
                    msg.is_fd,
                )
        except Exception as exc:  # python-can raises several types for corrupt objects
            stats.skipped["corrupt object"] += 1
            if stats.skipped["corrupt object"] <= 3:
                stats.problem(f"BLF objects python-can cannot read ({exc!r}); skipped")
        return n


def _u32(b: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Little-endian uint32 at byte offsets ``at`` of the byte array ``b`` (as int64)."""
    return (
        b[at].astype(np.int64)
        | b[at + 1].astype(np.int64) << 8
        | b[at + 2].astype(np.int64) << 16
        | b[at + 3].astype(np.int64) << 24
    )


def _objects_fast(
    buf: bytes, start_ns: int, ids: frozenset[int] | None, stats: ReadStats, handoff: _PythonCan
) -> Iterator[Frame]:
    """:func:`_objects` with the object walk and the ID filter done by numpy.

    Candidate objects are the ``LOBJ`` signatures in the buffer; when they form an unbroken
    chain (each starts where the previous one ends, up to the padding) of classic CAN frames
    with sane headers they are the objects, and only the frames of wanted IDs reach Python.
    Anything else (other object types, a signature inside a payload, corruption, times beyond
    int64 nanoseconds) is left to the plain walk of :func:`_objects`.
    """
    b = np.frombuffer(buf, np.uint8)
    n = len(b)
    if n < 64 or ids is None:
        return (yield from _objects(buf, start_ns, ids, stats, handoff))
    sig = np.flatnonzero((b[:-3] == 0x4C) & (b[1:-2] == 0x4F) & (b[2:-1] == 0x42) & (b[3:] == 0x4A))
    sig = sig[sig + 16 <= n]
    if len(sig) == 0 or sig[0] != 0:
        return (yield from _objects(buf, start_ns, ids, stats, handoff))
    size = _u32(b, sig + 8)
    ends = sig + size
    complete = ends <= n
    k = int(np.argmin(complete)) if not complete.all() else len(sig)
    pos, size, ends = sig[:k], size[:k], ends[:k]
    gaps = pos[1:] - ends[:-1]
    if len(pos) == 0 or (size < 16).any() or (gaps < 0).any() or (gaps >= 8).any():
        return (yield from _objects(buf, start_ns, ids, stats, handoff))
    # The first incomplete object continues in the next container.
    rest = int(sig[k]) if k < len(sig) else int(ends[-1] + size[-1] % 4)
    obj_type = _u32(b, pos + 12)
    hsize = b[pos + 4].astype(np.int64) | b[pos + 5].astype(np.int64) << 8
    is_can = (obj_type == CAN_MESSAGE) | (obj_type == CAN_MESSAGE2)
    if not is_can.all() or (hsize < 32).any() or (hsize + _CAN_MSG.size > size).any():
        # Rare objects (CAN FD, error frames, markers): the plain walk keeps the time order.
        return (yield from _objects(buf, start_ns, ids, stats, handoff))
    data_at = pos + hsize
    raw_id = _u32(b, data_at + 4)
    want = np.isin(raw_id & 0x1FFFFFFF, np.fromiter(ids, np.int64))
    sel_pos = pos[want]
    sel_data = data_at[want]
    if len(sel_pos) == 0:
        return rest
    flags = _u32(b, sel_pos + 16)
    high = _u32(b, sel_pos + 28)
    if (high >= _FAST_HIGH_LIMIT).any():  # times near or past int64 ns: exact Python ints
        return (yield from _objects(buf, start_ns, ids, stats, handoff))
    stamp = _u32(b, sel_pos + 24) | high << 32  # uint64 timestamp
    stamp = np.where(flags == _TEN_MICS, stamp * 10_000, (stamp + 500) // 1000 * 1000)
    mflags = b[sel_data + 2]
    dlc = np.minimum(b[sel_data + 3], 8)
    chan = (b[sel_data].astype(np.int64) | b[sel_data + 1].astype(np.int64) << 8) - 1
    sel_id = raw_id[want]
    remote = (mflags & _REMOTE) != 0
    if remote.any():
        stats.skipped["remote frame"] += int(remote.sum())
    for t, fid, d, length, ch, r in zip(
        (stamp + start_ns).tolist(),
        sel_id.tolist(),
        (sel_data + 8).tolist(),
        dlc.tolist(),
        chan.tolist(),
        remote.tolist(),
        strict=True,
    ):
        if not r:
            yield Frame(t, fid & 0x1FFFFFFF, buf[d : d + length], bool(fid & _EXT), ch)
    return rest


def _objects(
    buf: bytes, start_ns: int, ids: frozenset[int] | None, stats: ReadStats, handoff: _PythonCan
) -> Iterator[Frame]:
    """Frames in ``buf``; returns the offset of the first incomplete object.

    Runs of objects that are not classic CAN frames go to python-can together (``handoff``),
    in their place in the file.
    """
    size_type = _SIZE_TYPE.unpack_from
    u32 = _U32.unpack_from
    v1 = _V1_FLAGS_TS.unpack_from
    can_msg = _CAN_MSG.unpack_from
    end = len(buf)
    pos = 0
    skipped = stats.skipped
    run_at, run_n = 0, 0  # the run of objects for python-can: start, count
    while pos + 16 <= end:
        if buf[pos : pos + 4] != b"LOBJ":
            found = buf.find(b"LOBJ", pos, pos + 8)
            if found < 0:
                if end - pos < 8:
                    break
                skipped["corrupt object"] += 1
                found = buf.find(b"LOBJ", pos)
                if found < 0:
                    pos = end
                    break
            if run_n:
                yield from handoff.objects(buf[run_at:pos], run_n)
                run_n = 0
            pos = found
            continue
        obj_size, obj_type = size_type(buf, pos + 8)
        if pos + obj_size > end:
            break
        if obj_size < 16:
            skipped["corrupt object"] += 1
            pos += 4
            continue
        if obj_type in _CAN_TYPES:
            if run_n:
                yield from handoff.objects(buf[run_at:pos], run_n)
                run_n = 0
            hsize = buf[pos + 4] | buf[pos + 5] << 8
            if hsize < 32 or hsize + _CAN_MSG.size > obj_size:
                skipped["corrupt object"] += 1
            else:
                yield from _frame(buf, pos, hsize, start_ns, ids, stats, u32, v1, can_msg)
        elif not run_n:
            run_at, run_n = pos, 1
        else:
            run_n += 1
        pos += obj_size
        pos += obj_size % 4
    if run_n:
        yield from handoff.objects(buf[run_at : min(pos, end)], run_n)
    return min(pos, end)


def _frame(
    buf: bytes,
    pos: int,
    hsize: int,
    start_ns: int,
    ids: frozenset[int] | None,
    stats: ReadStats,
    u32: Callable[[bytes, int], tuple[int]],
    v1: Callable[[bytes, int], tuple[int, int]],
    can_msg: Callable[[bytes, int], tuple[int, int, int, int, bytes]],
) -> Iterator[Frame]:
    """The classic CAN frame of the object at ``pos``, if wanted."""
    can_id = u32(buf, pos + hsize + 4)[0]
    if ids is not None and (can_id & 0x1FFFFFFF) not in ids:
        return
    flags, ts = v1(buf, pos + 16)
    ch, mflags, dlc, can_id, payload = can_msg(buf, pos + hsize)
    if mflags & _REMOTE:
        stats.skipped["remote frame"] += 1
        return
    t_ns = start_ns + (ts * 10_000 if flags == _TEN_MICS else _us(ts))
    if t_ns > MAX_T_NS:
        stats.skipped["timestamp out of range"] += 1
        return
    yield Frame(t_ns, can_id & 0x1FFFFFFF, payload[: min(dlc, 8)], bool(can_id & _EXT), ch - 1)
