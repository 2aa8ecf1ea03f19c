"""Malformed logs: never a traceback, a hang or an unbounded allocation (issue 23, 3 and 25, 5).

The crafted files are in tests/data/bad_input (make_bad_inputs.py writes them); the large cases
(a gzip bomb, FIFOs) are made here.
"""

from __future__ import annotations

import gzip
import importlib.util
import io
import itertools
import os
import resource
import struct
import zlib
from pathlib import Path

import can
import pytest

from vtms_ecu.cli.main import main
from vtms_ecu.errors import DataError
from vtms_ecu.recordings import Frame, ReadStats, read_frames, write_log
from vtms_ecu.recordings.blf import MAX_CONTAINER_BYTES
from vtms_ecu.safeio import INFLATE_FLOOR_BYTES

BAD = Path(__file__).resolve().parents[1] / "data" / "bad_input"
GOOD_LINES = 19  # the candump files hold 20 EngineData frames, one of them bad


def _read(path, ids=None) -> tuple[list[Frame], ReadStats]:
    stats = ReadStats()
    return list(read_frames([path], ids, stats)), stats


def test_a_bit_flipped_candump_line_is_skipped_and_counted():
    frames, stats = _read(BAD / "candump_bitflip.log")  # was: UnicodeDecodeError
    assert len(frames) == GOOD_LINES
    assert stats.skipped["unreadable line"] == 1
    assert any("candump_bitflip.log:11" in p for p in stats.problems)


def test_a_timestamp_of_1e15_s_is_out_of_range():
    frames, stats = _read(BAD / "candump_time_1e15.log")  # was: OverflowError in replay
    assert len(frames) == GOOD_LINES
    assert stats.skipped["timestamp out of range"] == 1


def test_replay_of_the_1e15_log_exits_0(tmp_path, capsys):
    out = tmp_path / "r.csv"
    assert main(["replay", str(BAD / "candump_time_1e15.log"), "--out", str(out)]) == 0
    assert "timestamp out of range 1" in capsys.readouterr().out


def test_candump_error_frames_are_error_frames_not_extended_data():
    frames, stats = _read(BAD / "candump_error_frame.log")
    assert len(frames) == 20  # the data frames, none with the error class as its ID
    assert all(f.arbitration_id == 0x100 and not f.is_extended for f in frames)
    assert stats.skipped["error frame"] == 1


def test_candump_fd_frames_are_marked_fd():
    frames, _ = _read(BAD / "candump_fd_8_bytes.log")
    assert [f.is_fd for f in frames].count(True) == 1
    assert len(frames) == 20 and all(len(f.data) == 8 for f in frames)


def test_a_blf_container_declaring_4_gib_is_skipped_without_allocating_it():
    assert MAX_CONTAINER_BYTES < 1 << 32
    frames, stats = _read(BAD / "blf_container_4gib.blf")  # was: MemoryError
    assert frames == []
    assert any("declares 4294967295 bytes" in p for p in stats.problems)


def _write_gzip_bomb(path: Path, inflated: int) -> None:
    """A gzip file of ``inflated`` zero bytes in a few kB: one member of 64 MiB of zeros,
    repeated (gzip readers read concatenated members as one stream)."""
    member = gzip.compress(b"\0" * (64 << 20), compresslevel=6)
    with path.open("wb") as f:
        for _ in range(inflated // (64 << 20)):
            f.write(member)


@pytest.fixture(scope="module")
def bombs(tmp_path_factory) -> dict[int, Path]:
    """Bombs of 3 GiB (the case found) and 1 GiB (cheaper to inflate to the limit)."""
    out = {}
    for gib in (1, 3):
        out[gib] = tmp_path_factory.mktemp("bomb") / f"bomb{gib}.gz"
        _write_gzip_bomb(out[gib], gib << 30)  # ~1 MB on disk per GiB
    return out


@pytest.mark.parametrize(("suffix", "gib"), [(".log", 3), (".blf", 1), (".asc", 1), (".csv", 1)])
def test_a_gzip_bomb_stops_at_the_inflate_limit_in_bounded_memory(tmp_path, suffix, gib, bombs):
    bomb = tmp_path / f"bomb{suffix}.gz"
    bomb.symlink_to(bombs[gib])
    assert bomb.stat().st_size < 4 << 20
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    frames, stats = _read(bomb)  # was: MemoryError
    grown_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
    assert frames == []
    assert stats.problems  # a line naming the file: inflate limit, or "not a BLF file"
    # Bounded: far below the 3 GiB (the limit is INFLATE_FLOOR_BYTES; readers hold 8 MiB).
    assert grown_kib * 1024 < INFLATE_FLOOR_BYTES
    if suffix == ".log":
        assert any("inflates to more than" in p for p in stats.problems)


def test_a_truncated_gzip_log_keeps_what_was_read(tmp_path, traffic):
    path = tmp_path / "cut.log.gz"
    write_log(path, traffic[:3000])
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    frames, stats = _read(path)
    assert 0 < len(frames) < 3000
    assert any("truncated" in p for p in stats.problems)


@pytest.mark.parametrize("kind", ["fifo", "symlink to /dev/zero", "directory"])
def test_only_regular_files_are_read(tmp_path, kind):
    path = tmp_path / "x.log"
    if kind == "fifo":
        os.mkfifo(path)  # was: blocks for ever
    elif kind == "directory":
        path.mkdir()
    else:
        path.symlink_to("/dev/zero")  # was: MemoryError
    with pytest.raises(DataError, match="not a log file"):
        list(read_frames([path]))


def test_a_symlink_to_a_regular_log_is_read(tmp_path, traffic):
    real = tmp_path / "real.log"
    write_log(real, traffic[:10])
    link = tmp_path / "link.log"
    link.symlink_to(real)
    assert len(_read(link)[0]) == 10


@pytest.mark.skipif(importlib.util.find_spec("asammdf") is None, reason="needs asammdf")
def test_a_truncated_mf4_gives_one_problem_line_and_no_destructor_traceback(
    tmp_path, traffic, capfd
):
    full = tmp_path / "full.mf4"
    write_log(full, traffic[:2000])
    cut = tmp_path / "cut.mf4"
    cut.write_bytes(full.read_bytes()[: full.stat().st_size // 2])
    frames, stats = _read(cut)
    assert frames == []
    assert len(stats.problems) == 1 and "cannot be read as .mf4" in stats.problems[0]
    err = capfd.readouterr().err
    assert "Traceback" not in err and "Exception ignored" not in err


# --- BLF: what the fast path does not decode goes to python-can (issue 25, 5) -----------------
def _python_can_blf(path: Path, messages: list[can.Message], compression: int = 6) -> None:
    with can.BLFWriter(path, compression_level=compression) as w:
        for m in messages:
            w.on_message_received(m)


def _theirs(path: Path) -> list[tuple]:
    return [
        (m.arbitration_id, bytes(m.data), m.is_fd, m.is_error_frame) for m in can.BLFReader(path)
    ]


def test_blf_can_fd_frames_written_by_python_can_are_read(tmp_path):
    # 300 FD frames (object type 100) gave 0 frames before.
    msgs = [
        can.Message(
            timestamp=1e9 + i * 0.01, arbitration_id=0x100, data=bytes(range(12)), is_fd=True
        )
        for i in range(300)
    ]
    path = tmp_path / "fd.blf"
    _python_can_blf(path, msgs)
    for ids in (None, {0x100}):
        frames, _ = _read(path, ids)
        assert [(f.arbitration_id, f.data, f.is_fd, False) for f in frames] == _theirs(path)
        assert len(frames) == 300


def test_blf_can_fd_64_objects_are_read_as_python_can_reads_them(tmp_path):
    # Type 101, what Vector tools write for FD channels; python-can reads but does not write it.
    from can.io import blf as pcblf

    path = tmp_path / "fd64.blf"
    _python_can_blf(path, [can.Message(timestamp=1e9, arbitration_id=0x7FF, data=b"x")])
    data = bytearray(path.read_bytes())
    objects = b""
    for i in range(50):
        body = pcblf.CAN_FD_MSG_64_STRUCT.pack(
            1, 9, 12, 0, 0x100, 0, 0x1000, 0, 0, 0, 0, 0, 0, 0, 0
        ) + bytes(range(12))
        head = 16 + pcblf.OBJ_HEADER_V1_STRUCT.size
        objects += pcblf.OBJ_HEADER_BASE_STRUCT.pack(
            b"LOBJ", head, 1, head + len(body), pcblf.CAN_FD_MESSAGE_64
        )
        objects += pcblf.OBJ_HEADER_V1_STRUCT.pack(2, 0, 0, i * 10_000_000) + body
    packed = zlib.compress(objects)
    size = 32 + len(packed)
    container = pcblf.OBJ_HEADER_BASE_STRUCT.pack(b"LOBJ", 16, 1, size, pcblf.LOG_CONTAINER)
    container += pcblf.LOG_CONTAINER_STRUCT.pack(pcblf.ZLIB_DEFLATE, len(objects)) + packed
    header_size = struct.unpack_from("<L", data, 4)[0]
    path.write_bytes(bytes(data[:header_size]) + container + bytes(len(container) % 4))
    frames, _stats = _read(path, {0x100})
    assert len(frames) == 50 and all(f.is_fd and len(f.data) == 12 for f in frames)
    assert [(f.arbitration_id, f.data, True, False) for f in frames] == _theirs(path)
    assert [f.t_ns - frames[0].t_ns for f in frames[:3]] == [0, 10_000_000, 20_000_000]


def test_blf_error_frames_are_counted_and_data_frames_kept_in_order(tmp_path):
    msgs = []
    for i in range(200):
        t = 1e9 + i * 0.01
        msgs.append(can.Message(timestamp=t, arbitration_id=0x100, data=bytes([i % 256] * 8)))
        if i % 10 == 0:
            msgs.append(can.Message(timestamp=t, is_error_frame=True, arbitration_id=0x4))
        if i % 7 == 0:
            msgs.append(can.Message(timestamp=t, arbitration_id=0x101, data=b"fd", is_fd=True))
    path = tmp_path / "mixed.blf"
    _python_can_blf(path, msgs)
    frames, stats = _read(path)
    assert stats.skipped["error frame"] == 20
    theirs = [t for t in _theirs(path) if not t[3]]
    assert [(f.arbitration_id, f.data, f.is_fd, False) for f in frames] == theirs
    assert all(b.t_ns >= a.t_ns for a, b in itertools.pairwise(frames))


def test_blf_uncompressed_containers_written_by_python_can(tmp_path):
    msgs = [
        can.Message(timestamp=1e9 + i * 0.01, arbitration_id=0x100, data=b"12345678")
        for i in range(500)
    ]
    path = tmp_path / "plain.blf"
    _python_can_blf(path, msgs, compression=0)
    frames, stats = _read(path, {0x100})
    assert len(frames) == 500 and not stats.problems


def test_blf_container_of_an_unknown_compression_method_is_handed_over_and_counted(tmp_path):
    path = tmp_path / "method.blf"
    msgs = [
        can.Message(timestamp=1e9 + i * 0.01, arbitration_id=0x100, data=b"12345678")
        for i in range(100)
    ]
    _python_can_blf(path, msgs)
    data = bytearray(path.read_bytes())
    header_size = struct.unpack_from("<L", data, 4)[0]
    struct.pack_into("<H", data, header_size + 16, 7)  # the first container's method
    path.write_bytes(bytes(data))
    frames, stats = _read(path)
    # python-can cannot inflate method 7 either: counted, reported, no frame invented.
    assert stats.skipped["BLF container method 7"] >= 1
    assert any("compression method 7" in p for p in stats.problems)
    assert len(frames) < 100


def test_stream_readers_never_load_the_whole_file(tmp_path, traffic):
    # A 40 MB candump log read through an 8 MiB window.
    path = tmp_path / "big.log"
    one = io.BytesIO()
    for f in traffic[:2000]:
        one.write(
            b"(%d.%06d) can0 %03X#%s\n"
            % (f.t_ns // 10**9, f.t_ns // 1000 % 10**6, f.arbitration_id, f.data.hex().encode())
        )
    block = one.getvalue()
    with path.open("wb") as fh:
        for _ in range(40 * (1 << 20) // len(block)):
            fh.write(block)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    n = sum(1 for _ in read_frames([path], {0x999}))
    grown_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before
    assert n == 0
    assert grown_kib < 30 * 1024  # well under the file's 40 MB: chunks of 8 MiB
