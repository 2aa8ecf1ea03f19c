"""The file on disk: atomic replacement, a verdict for every bad file, bad files set aside."""

from __future__ import annotations

import json
import logging
import os

import pytest

from vtms_ecu.errors import StateFileError
from vtms_ecu.persistence.fileformat import LoadStatus, encode
from vtms_ecu.persistence.store import (
    check_state_path,
    load_for_start,
    read_state,
    remove_stale_temporaries,
    write_atomic,
)

from .conftest import stored

NOW_NS = 1_765_000_000 * 1_000_000_000


def _load(path, vehicle, now_ns=NOW_NS + 10**9):
    return load_for_start(
        path, vehicle_id=vehicle.id, vehicle_digest=vehicle.digest, now_wall_ns=now_ns
    )


def test_write_atomic_replaces_and_leaves_no_temporary(tmp_path, vehicle, hot_state):
    path = tmp_path / "state.json"
    path.write_bytes(b"old")
    data = encode(stored(vehicle, hot_state, NOW_NS))
    write_atomic(path, data)
    assert path.read_bytes() == data
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json"]


def test_failed_write_keeps_the_previous_file(tmp_path, vehicle, hot_state):
    path = tmp_path / "state.json"
    good = encode(stored(vehicle, hot_state, NOW_NS))
    write_atomic(path, good)
    (tmp_path / "target-is-dir").mkdir()
    with pytest.raises(OSError):  # renaming a file over a directory fails
        write_atomic(tmp_path / "target-is-dir", good)
    assert path.read_bytes() == good
    assert sorted(p.name for p in tmp_path.iterdir()) == ["state.json", "target-is-dir"]


def test_good_file_loads_with_one_info_line(tmp_path, vehicle, hot_state, caplog):
    path = tmp_path / "state.json"
    write_atomic(path, encode(stored(vehicle, hot_state, NOW_NS)))
    with caplog.at_level(logging.INFO, logger="vtms_ecu.persistence"):
        out = _load(path, vehicle)
    assert out.usable and out.set_aside_as is None and path.exists()
    assert len(caplog.records) == 1 and "ok" in caplog.records[0].getMessage()


def test_missing_file_is_a_cold_start_without_set_aside(tmp_path, vehicle, caplog):
    with caplog.at_level(logging.INFO, logger="vtms_ecu.persistence"):
        out = _load(tmp_path / "state.json", vehicle)
    assert out.status is LoadStatus.MISSING and out.set_aside_as is None
    assert len(caplog.records) == 1 and "cold start" in caplog.records[0].getMessage()


def _bad_files(vehicle, hot_state):
    good = encode(stored(vehicle, hot_state, NOW_NS))
    doc = json.loads(good)
    other = dict(doc, vehicle={"id": "another-car", "digest": "x"})
    future = encode(stored(vehicle, hot_state, NOW_NS + 3600 * 10**9))
    return {
        LoadStatus.TRUNCATED: good[: len(good) // 2],
        LoadStatus.CORRUPT: good.replace(b'"oil": 3', b'"oil": 4'),
        LoadStatus.WRONG_VERSION: good.replace(b'"version": 2', b'"version": 9'),
        LoadStatus.OTHER_VEHICLE: _resign(other),
        LoadStatus.FUTURE_DATED: future,
    }


def _resign(doc):
    from .test_fileformat import _resign as resign

    return resign(doc)


@pytest.mark.parametrize(
    "status",
    [
        LoadStatus.TRUNCATED,
        LoadStatus.CORRUPT,
        LoadStatus.WRONG_VERSION,
        LoadStatus.OTHER_VEHICLE,
        LoadStatus.FUTURE_DATED,
    ],
)
def test_bad_file_is_set_aside_with_one_warning(tmp_path, vehicle, hot_state, caplog, status):
    data = _bad_files(vehicle, hot_state)[status]
    path = tmp_path / "state.json"
    path.write_bytes(data)
    with caplog.at_level(logging.INFO, logger="vtms_ecu.persistence"):
        out = _load(path, vehicle)
    assert out.status is status
    assert not path.exists()
    assert out.set_aside_as is not None and out.set_aside_as.read_bytes() == data
    assert out.set_aside_as.name.startswith(f"state.json.{status.value}-")
    [record] = caplog.records
    assert record.levelno == logging.WARNING
    assert status.value in record.getMessage() and "cold start" in record.getMessage()


def test_set_aside_never_overwrites_an_earlier_one(tmp_path, vehicle):
    path = tmp_path / "state.json"
    names = set()
    for _ in range(3):
        path.write_bytes(b"{garbage")
        out = _load(path, vehicle)
        names.add(out.set_aside_as.name)
    assert len(names) == 3


def test_unreadable_path_is_reported_not_raised(tmp_path, vehicle):
    path = tmp_path / "state.json"
    path.mkdir()
    out = _load(path, vehicle)
    assert out.status is LoadStatus.NOT_A_FILE and path.is_dir()  # kept: not ours to move


def test_stale_temporaries_are_removed(tmp_path):
    (tmp_path / ".vtms-state-abc.tmp").write_bytes(b"half")
    (tmp_path / "keep.json").write_bytes(b"x")
    assert remove_stale_temporaries(tmp_path) == 1
    assert [p.name for p in tmp_path.iterdir()] == ["keep.json"]


def test_read_state_inspection(tmp_path, vehicle, hot_state):
    path = tmp_path / "state.json"
    write_atomic(path, encode(stored(vehicle, hot_state, NOW_NS)))
    d = read_state(path, vehicle_id=None, vehicle_digest=None, now_wall_ns=None)
    assert d.status is LoadStatus.OK


def test_check_state_path(tmp_path):
    check_state_path(tmp_path / "state.json")
    with pytest.raises(StateFileError, match="does not exist"):
        check_state_path(tmp_path / "nowhere" / "state.json")
    if os.geteuid() != 0:  # root may write anywhere
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        with pytest.raises(StateFileError, match="not writable"):
            check_state_path(ro / "state.json")
