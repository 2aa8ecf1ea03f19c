"""A fast reader of Vector BLF files that filters frame IDs before building any object.

The layout follows python-can's ``can.io.blf`` (file header, zlib-compressed log containers
holding ``LOBJ`` objects); only CAN frames (object types 1 and 86, and 100 for CAN FD) are
returned, error frames and other objects are counted and skipped. An object of an unwanted ID
costs two ``struct.unpack_from`` calls. Timestamps are exact integer nanoseconds.
"""

from __future__ import annotations

import datetime
import struct
import zlib
from collections.abc import Iterator
from typing import TYPE_CHECKING

import numpy as np

from .frames import Frame

if TYPE_CHECKING:
    from .logformats import ReadStats

_FILE_HEADER = struct.Struct("<4sLBBBBBBBBQQLL8H8H")
_OBJ_BASE = struct.Struct("<4sHHLL")  # signature, header size, header version, size, type
_SIZE_TYPE = struct.Struct("<LL")
_V1_FLAGS_TS = struct.Struct("<L4xQ")  # flags, client index, object version, timestamp
_V2_FLAGS_TS = struct.Struct("<L4xQ")  # flags, status, pad, object version, timestamp
_CONTAINER = struct.Struct("<H6xL4x")  # compression method, uncompressed size
_U32 = struct.Struct("<L")
_CAN_MSG = struct.Struct("<HBBL8s")  # channel, flags, dlc, id, data
_CAN_FD_MSG = struct.Struct("<HBBLLBBB5x64s")

CAN_MESSAGE, LOG_CONTAINER, CAN_ERROR_EXT, CAN_MESSAGE2, CAN_FD_MESSAGE = 1, 10, 73, 86, 100
_CAN_TYPES = (CAN_MESSAGE, CAN_MESSAGE2)
_EXT = 0x80000000
_REMOTE = 0x80
_TEN_MICS = 1
NS_PER_S = 1_000_000_000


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
    data: bytes, name: str, ids: frozenset[int] | None, stats: ReadStats
) -> Iterator[Frame]:
    if len(data) < _FILE_HEADER.size or data[:4] != b"LOGG":
        stats.problem(f"{name}: not a BLF file (no LOGG header)")
        return
    header = _FILE_HEADER.unpack_from(data, 0)
    start_ns = _start_ns(header[14:22])
    pos = header[1]
    end = len(data)
    tail = b""
    while pos + _OBJ_BASE.size <= end:
        sig, _hsize, _hver, obj_size, obj_type = _OBJ_BASE.unpack_from(data, pos)
        if sig != b"LOBJ":
            found = data.find(b"LOBJ", pos, pos + 8)
            if found < 0:
                stats.problem(f"{name}: corrupt at byte {pos}, rest of the file skipped")
                return
            pos = found
            continue
        if obj_size < _OBJ_BASE.size or pos + obj_size > end:
            stats.problem(f"{name}: truncated at byte {pos}, rest of the file skipped")
            break
        if obj_type == LOG_CONTAINER:
            method, size = _CONTAINER.unpack_from(data, pos + _OBJ_BASE.size)
            raw = data[pos + _OBJ_BASE.size + _CONTAINER.size : pos + obj_size]
            try:
                payload = zlib.decompress(raw, 15, size) if method == 2 else raw
            except zlib.error as exc:
                stats.problem(f"{name}: corrupt container at byte {pos} ({exc}); skipped")
                payload = b""
                tail = b""
            buf = tail + payload if tail else payload
            rest = yield from _objects_fast(buf, start_ns, ids, stats)
            tail = buf[rest:]
        pos += obj_size
        pos += obj_size % 4  # objects are padded to 4 bytes
    if tail.strip(b"\x00"):
        stats.problem(f"{name}: ends inside an object, {len(tail)} bytes skipped")


def _u32(b: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Little-endian uint32 at byte offsets ``at`` of the byte array ``b`` (as int64)."""
    return (
        b[at].astype(np.int64)
        | b[at + 1].astype(np.int64) << 8
        | b[at + 2].astype(np.int64) << 16
        | b[at + 3].astype(np.int64) << 24
    )


def _objects_fast(
    buf: bytes, start_ns: int, ids: frozenset[int] | None, stats: ReadStats
) -> Iterator[Frame]:
    """:func:`_objects` with the object walk and the ID filter done by numpy.

    Candidate objects are the ``LOBJ`` signatures in the buffer; when they form an unbroken
    chain (each starts where the previous one ends, up to the padding) they are the objects, and
    only the frames of wanted IDs reach Python. Anything else (a signature inside a payload,
    corruption) is left to the plain walk of :func:`_objects`.
    """
    b = np.frombuffer(buf, np.uint8)
    n = len(b)
    if n < 64 or ids is None:
        return (yield from _objects(buf, start_ns, ids, stats))
    sig = np.flatnonzero((b[:-3] == 0x4C) & (b[1:-2] == 0x4F) & (b[2:-1] == 0x42) & (b[3:] == 0x4A))
    sig = sig[sig + 16 <= n]
    if len(sig) == 0 or sig[0] != 0:
        return (yield from _objects(buf, start_ns, ids, stats))
    size = _u32(b, sig + 8)
    ends = sig + size
    complete = ends <= n
    k = int(np.argmin(complete)) if not complete.all() else len(sig)
    pos, size, ends = sig[:k], size[:k], ends[:k]
    gaps = pos[1:] - ends[:-1]
    if len(pos) == 0 or (size < 16).any() or (gaps < 0).any() or (gaps >= 8).any():
        return (yield from _objects(buf, start_ns, ids, stats))
    # The first incomplete object continues in the next container.
    rest = int(sig[k]) if k < len(sig) else int(ends[-1] + size[-1] % 4)
    obj_type = _u32(b, pos + 12)
    hsize = b[pos + 4].astype(np.int64) | b[pos + 5].astype(np.int64) << 8
    is_can = (obj_type == CAN_MESSAGE) | (obj_type == CAN_MESSAGE2)
    if not is_can.all():
        # Rare objects (CAN FD, error frames, markers): the plain walk keeps the time order.
        return (yield from _objects(buf, start_ns, ids, stats))
    can_pos = pos[is_can]
    data_at = can_pos + hsize[is_can]
    raw_id = _u32(b, data_at + 4)
    want = np.isin(raw_id & 0x1FFFFFFF, np.fromiter(ids, np.int64))
    sel_pos = can_pos[want]
    sel_data = data_at[want]
    if len(sel_pos) == 0:
        return rest
    flags = _u32(b, sel_pos + 16)
    stamp = _u32(b, sel_pos + 24) | _u32(b, sel_pos + 28) << 32  # uint64 timestamp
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
    buf: bytes, start_ns: int, ids: frozenset[int] | None, stats: ReadStats
) -> Iterator[Frame]:
    """Frames in ``buf``; returns the offset of the first incomplete object."""
    size_type = _SIZE_TYPE.unpack_from
    u32 = _U32.unpack_from
    v1 = _V1_FLAGS_TS.unpack_from
    can_msg = _CAN_MSG.unpack_from
    end = len(buf)
    pos = 0
    skipped = stats.skipped
    while pos + 16 <= end:
        if buf[pos : pos + 4] != b"LOBJ":
            found = buf.find(b"LOBJ", pos, pos + 8)
            if found < 0:
                if end - pos < 8:
                    return pos
                skipped["corrupt object"] += 1
                found = buf.find(b"LOBJ", pos)
                if found < 0:
                    return end
            pos = found
            continue
        obj_size, obj_type = size_type(buf, pos + 8)
        if pos + obj_size > end:
            return pos
        if obj_size < 16:
            skipped["corrupt object"] += 1
            pos += 4
            continue
        if obj_type in _CAN_TYPES:
            hsize = buf[pos + 4] | buf[pos + 5] << 8
            can_id = u32(buf, pos + hsize + 4)[0]
            if ids is None or (can_id & 0x1FFFFFFF) in ids:
                flags, ts = v1(buf, pos + 16)
                _ch, mflags, dlc, can_id, payload = can_msg(buf, pos + hsize)
                if mflags & _REMOTE:
                    skipped["remote frame"] += 1
                else:
                    t_ns = start_ns + (ts * 10_000 if flags == _TEN_MICS else _us(ts))
                    yield Frame(
                        t_ns,
                        can_id & 0x1FFFFFFF,
                        payload[: min(dlc, 8)],
                        bool(can_id & _EXT),
                        _ch - 1,
                    )
        elif obj_type == CAN_FD_MESSAGE:
            hsize = buf[pos + 4] | buf[pos + 5] << 8
            ch, _f, _dlc, can_id, _l, _b, _fd, valid, payload = _CAN_FD_MSG.unpack_from(
                buf, pos + hsize
            )
            if ids is None or (can_id & 0x1FFFFFFF) in ids:
                flags, ts = v1(buf, pos + 16)
                t_ns = start_ns + (ts * 10_000 if flags == _TEN_MICS else _us(ts))
                yield Frame(t_ns, can_id & 0x1FFFFFFF, payload[:valid], bool(can_id & _EXT), ch - 1)
        elif obj_type == CAN_ERROR_EXT:
            skipped["error frame"] += 1
        else:
            skipped[f"BLF object type {obj_type}"] += 1
        pos += obj_size
        pos += obj_size % 4
    return pos
