"""Fuzzing every CAN log reader: mutated real files never raise, hang or return nonsense.

Each example writes a mutated copy of a small log written by python-can (or the project's own
candump writer) and reads it back with :func:`read_frames`: the result is frames with times
in int64 nanoseconds, never going backwards, payloads of at most 64 bytes, and the problems
in ``ReadStats``; never an exception other than the DataError of an unusable file.
"""

from __future__ import annotations

import gzip
import importlib.util
import itertools
import tempfile
from pathlib import Path

import pytest
from fuzz_profile import fuzz
from hypothesis import given
from hypothesis import strategies as st
from mutate import mutated

from vtms_ecu.errors import DataError
from vtms_ecu.recordings import Frame, ReadStats, read_frames, write_log

INT64_MAX = (1 << 63) - 1
SUFFIXES = [".log", ".asc", ".blf", ".trc", ".csv", ".log.gz", ".blf.gz"]
HAS_MF4 = importlib.util.find_spec("asammdf") is not None


def _frames() -> list[Frame]:
    out = []
    for i in range(60):
        out.append(Frame(1_700_000_000_000_000_000 + i * 20_000_000, 0x100, bytes([i] * 8)))
        if i % 5 == 0:
            out.append(Frame(out[-1].t_ns, 0x18FF0001, bytes([i, 1, 2]), is_extended=True))
    return out


@pytest.fixture(scope="module")
def originals(tmp_path_factory) -> dict[str, bytes]:
    base = tmp_path_factory.mktemp("originals")
    out = {}
    for suffix in SUFFIXES + ([".mf4"] if HAS_MF4 else []):
        path = base / f"x{suffix}"
        if suffix == ".blf.gz":  # python-can writes no gzip BLF: compress a plain one
            write_log(base / "x.blf", _frames())
            path.write_bytes(gzip.compress((base / "x.blf").read_bytes()))
        else:
            write_log(path, _frames())
        out[suffix] = path.read_bytes()
    return out


def _check(path: Path, ids) -> None:
    stats = ReadStats()
    try:
        frames = list(read_frames([path], ids, stats))
    except DataError:
        return  # an unusable file, one line (e.g. a header python-can refuses)
    for f in frames:
        assert 0 <= f.t_ns <= INT64_MAX
        assert len(f.data) <= 64
        assert ids is None or f.arbitration_id in ids
    assert all(b.t_ns >= a.t_ns for a, b in itertools.pairwise(frames))
    assert stats.frames == len(frames)


@pytest.mark.parametrize("suffix", SUFFIXES)
@pytest.mark.parametrize("ids", [None, frozenset({0x100})], ids=["all", "filtered"])
@fuzz(10)
@given(data=st.data())
def test_a_mutated_log_reads_without_an_exception(originals, suffix, ids, data):
    blob = data.draw(mutated(originals[suffix]))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"m{suffix}"
        path.write_bytes(blob)
        _check(path, ids)


@pytest.mark.skipif(not HAS_MF4, reason="needs asammdf (the mf4 extra)")
@fuzz(6)  # asammdf takes ~0.5 s for each broken file
@given(data=st.data())
def test_a_mutated_mf4_reads_without_an_exception(originals, data):
    blob = data.draw(mutated(originals[".mf4"]))
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "m.mf4"
        path.write_bytes(blob)
        _check(path, None)


@pytest.mark.parametrize("suffix", [".log", ".blf", ".asc"])
@fuzz(20)
@given(blob=st.binary(max_size=2048))
def test_random_bytes_read_without_an_exception(suffix, blob):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / f"r{suffix}"
        path.write_bytes(blob)
        _check(path, None)


_LINE = st.builds(
    lambda sec, frac, chan, can_id, sep, payload: (
        f"({sec}.{frac}) {chan} {can_id}{sep}{payload}\n".encode()
    ),
    st.integers(0, 10**20),
    st.text("0123456789", max_size=12),
    st.sampled_from(["can0", "vcan0", "c\u00e4n", ""]),
    st.text("0123456789abcdefABCDEF", min_size=0, max_size=10),
    st.sampled_from(["#", "##", "##1", "#R", "###"]),
    st.text("0123456789abcdefRr", max_size=140),
)


@fuzz(30)
@given(lines=st.lists(_LINE, max_size=30))
def test_candump_lines_of_any_shape(lines):
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "l.log"
        path.write_bytes(b"".join(lines))
        _check(path, None)
