"""Log formats by suffix: real files from python-can's writers, read back; corruptions."""

from __future__ import annotations

import gzip
import importlib.util

import can
import pytest

from vtms_ecu.errors import DataError
from vtms_ecu.recordings import LOG_FORMATS, LOG_SUFFIXES, ReadStats, read_frames, write_log
from vtms_ecu.recordings.frames import Frame

WRITABLE = [".log", ".blf", ".asc", ".trc", ".csv", ".mf4"]


def _key(frames):
    return [(f.t_ns, f.arbitration_id, bytes(f.data), f.is_extended) for f in frames]


@pytest.fixture(scope="module")
def logs(tmp_path_factory, traffic):
    base = tmp_path_factory.mktemp("logs")
    paths = {}
    for suffix in WRITABLE:
        if suffix == ".mf4" and importlib.util.find_spec("asammdf") is None:
            continue  # the mf4 extra is not installed: its test skips
        paths[suffix] = base / f"drive{suffix}"
        write_log(paths[suffix], traffic)
    return paths


def test_every_python_can_reader_is_registered():
    assert set(can.io.player.MESSAGE_READERS) <= set(LOG_FORMATS)


def test_the_suffixes_the_help_lists_are_the_registry():
    assert LOG_SUFFIXES == tuple(sorted(LOG_FORMATS))


@pytest.mark.parametrize("suffix", WRITABLE)
def test_round_trip(logs, traffic, suffix):
    if suffix not in logs:
        pytest.skip("asammdf (the mf4 extra) is not installed")
    stats = ReadStats()
    back = list(read_frames([logs[suffix]], stats=stats))
    # Every format keeps the microsecond (the frames are on a microsecond grid).
    assert _key(back) == _key(traffic)
    assert not stats.problems and not stats.skipped


@pytest.mark.parametrize("suffix", [".log", ".blf", ".asc", ".trc"])
def test_id_filter_matches_python_cans_reader(logs, suffix):
    ids = {0x100, 0x120}
    ours = list(read_frames([logs[suffix]], ids))
    theirs = [
        (round(m.timestamp * 1e6) * 1000, m.arbitration_id, bytes(m.data), m.is_extended_id)
        for m in can.LogReader(logs[suffix])
        if m.arbitration_id in ids
    ]
    assert _key(ours) == theirs and len(theirs) > 1500


def test_gzip_suffix(tmp_path, traffic):
    path = tmp_path / "drive.log.gz"
    write_log(path, traffic[:500])
    assert _key(read_frames([path])) == _key(traffic[:500])


def test_unknown_suffix_and_missing_file(tmp_path):
    with pytest.raises(DataError, match=r"unknown log format '\.xyz'"):
        list(read_frames([tmp_path / "a.xyz"]))
    with pytest.raises(DataError, match="no such log file"):
        list(read_frames([tmp_path / "missing.blf"]))


def test_truncated_blf_keeps_what_was_read(logs, traffic, tmp_path):
    data = logs[".blf"].read_bytes()
    cut = tmp_path / "cut.blf"
    cut.write_bytes(data[: len(data) * 2 // 3])
    stats = ReadStats()
    back = list(read_frames([cut], stats=stats))
    assert 0 < len(back) < len(traffic)
    assert _key(back) == _key(traffic[: len(back)])  # a clean prefix, nothing invented
    assert any("truncated" in p for p in stats.problems)


def test_corrupt_blf_container_is_skipped(logs, traffic, tmp_path):
    data = bytearray(logs[".blf"].read_bytes())
    # Damage the compressed bytes of the first container (after the 144-byte file header).
    data[144 + 40 : 144 + 80] = bytes(40)
    bad = tmp_path / "bad.blf"
    bad.write_bytes(bytes(data))
    stats = ReadStats()
    back = list(read_frames([bad], stats=stats))
    assert stats.problems and len(back) < len(traffic)
    tail = _key(traffic)[-len(back) :] if back else []
    assert _key(back) == tail  # the later containers are read in full


def test_garbage_and_truncated_lines_in_candump(logs, traffic, tmp_path):
    lines = logs[".log"].read_text().splitlines(keepends=True)
    lines.insert(100, "this is not a frame\n")
    lines.insert(200, "(12.5) vcan0 1G0#00\n")
    text = "".join(lines)
    text = text[: len(text) - 7]  # the last line cut in the middle
    bad = tmp_path / "bad.log"
    bad.write_text(text)
    stats = ReadStats()
    back = list(read_frames([bad], stats=stats))
    assert stats.skipped["unreadable line"] == 3
    assert any("bad.log:101" in p for p in stats.problems)
    assert _key(back) == _key(traffic[:-1])


def test_garbage_line_in_csv(logs, traffic, tmp_path):
    lines = logs[".csv"].read_text().splitlines(keepends=True)
    lines.insert(50, "garbage,,\n")
    bad = tmp_path / "bad.csv"
    bad.write_text("".join(lines))
    stats = ReadStats()
    assert _key(read_frames([bad], stats=stats)) == _key(traffic)
    assert stats.skipped["unreadable line"] == 1


def test_backwards_timestamps_are_dropped_and_gaps_reported(tmp_path):
    frames = [
        Frame(0, 0x100, bytes(8)),
        Frame(10_000_000, 0x100, bytes(8)),
        Frame(5_000_000, 0x100, bytes(8)),  # backwards
        Frame(3_010_000_000, 0x100, bytes(8)),  # 3 s gap
    ]
    path = tmp_path / "jumps.log"
    write_log(path, frames)
    stats = ReadStats()
    back = list(read_frames([path], stats=stats))
    assert [f.t_ns for f in back] == [0, 10_000_000, 3_010_000_000]
    assert stats.skipped["timestamp backwards"] == 1
    assert stats.gaps == [(0.01, 3.0)]


def test_files_in_sequence_are_shifted_to_follow(tmp_path, traffic):
    a, b = tmp_path / "a.blf", tmp_path / "b.log"
    write_log(a, traffic[:100])
    write_log(b, traffic[:100])  # starts at the same time as a
    stats = ReadStats()
    back = list(read_frames([a, b], stats=stats))
    assert len(back) == 200 and stats.files == 2
    times = [f.t_ns for f in back]
    assert times == sorted(times)
    assert times[100] == times[99]  # b's first frame follows a's last one
    assert any("shifted" in p for p in stats.problems)


def test_truncated_gzip_is_a_problem_not_a_crash(tmp_path, traffic):
    path = tmp_path / "drive.blf"
    write_log(path, traffic[:2000])
    gz = tmp_path / "drive.blf.gz"
    gz.write_bytes(gzip.compress(path.read_bytes())[:-200])
    stats = ReadStats()
    assert list(read_frames([gz], stats=stats)) == []
    assert any("truncated" in p for p in stats.problems)
