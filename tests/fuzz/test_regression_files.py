"""Every crafted bad input in tests/data/bad_input through its reader: a verdict, a counted
repair or a one-line error of the project's tree, never an exception of another kind."""

from __future__ import annotations

from pathlib import Path

import pytest

from vtms_ecu.errors import VtmsError
from vtms_ecu.persistence.store import read_state
from vtms_ecu.recordings import ReadStats, read_frames, read_recording

BAD = Path(__file__).resolve().parents[1] / "data" / "bad_input"
FILES = sorted(p for p in BAD.iterdir() if p.suffix != ".py")


def test_the_regression_files_are_there() -> None:
    assert {p.suffix for p in FILES} == {".log", ".blf", ".csv", ".json"}


@pytest.mark.parametrize("path", FILES, ids=[p.name for p in FILES])
def test_regression_file(path: Path) -> None:
    if path.suffix == ".json":
        d = read_state(path, vehicle_id=None, vehicle_digest=None, now_wall_ns=None)
        assert not d.status.usable and d.reason
        return
    try:
        if path.suffix == ".csv":
            df = read_recording(path, "generic")
            assert df.attrs["repairs"]  # each crafted table needs a repair, reported
        else:
            stats = ReadStats()
            frames = list(read_frames([path], None, stats))
            # Each crafted log shows its defect: counted, reported, or (CAN FD) marked.
            assert stats.problems or stats.skipped or any(f.is_fd for f in frames)
    except VtmsError as exc:
        assert "\n" not in str(exc)
