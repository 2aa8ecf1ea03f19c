"""State files that cannot be used: set aside like a corrupt one, never a traceback, a hang, or
an exit that Restart=on-failure would turn into a crash loop (issue 23, 3 and 4)."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import pytest

from vtms_ecu.cli.main import main
from vtms_ecu.model.network import Model, State
from vtms_ecu.persistence.fileformat import LoadStatus, decode, encode, next_sequence
from vtms_ecu.persistence.runtime import StatePersistence
from vtms_ecu.persistence.store import load_for_start, read_state, write_atomic

from .conftest import stored

BAD = Path(__file__).resolve().parents[1] / "data" / "bad_input"
INT64_MAX = (1 << 63) - 1


def _bad(tmp_path: Path, kind: str) -> Path:
    path = tmp_path / "state.json"
    if kind == "integer 10**400":
        shutil.copy(BAD / "state_integer_10e400.json", path)
    elif kind == "symlink to /dev/zero":
        path.symlink_to("/dev/zero")
    elif kind == "fifo":
        os.mkfifo(path)
    return path


KINDS = ["integer 10**400", "symlink to /dev/zero", "fifo"]
VERDICT = {
    "integer 10**400": LoadStatus.IMPLAUSIBLE,
    "symlink to /dev/zero": LoadStatus.NOT_A_FILE,
    "fifo": LoadStatus.NOT_A_FILE,
}


@pytest.mark.parametrize("kind", KINDS)
def test_read_gives_a_verdict_without_reading_forever(tmp_path, kind):
    path = _bad(tmp_path, kind)
    t0 = time.monotonic()
    d = read_state(path, vehicle_id=None, vehicle_digest=None, now_wall_ns=None)
    assert d.status is VERDICT[kind], d.reason
    assert time.monotonic() - t0 < 1.0  # a FIFO blocked for ever, /dev/zero filled memory


def test_the_crafted_file_has_a_valid_checksum():
    # The 10**400 must reach the field checks, past the checksum, or the test above proves
    # nothing about them.
    d = decode(
        (BAD / "state_integer_10e400.json").read_bytes(),
        vehicle_id=None,
        vehicle_digest=None,
        now_wall_ns=None,
    )
    assert d.checksum_ok is True and "fire_deck" in d.reason


@pytest.mark.parametrize("kind", KINDS)
def test_start_sets_the_entry_aside_and_starts_cold(tmp_path, kind):
    path = _bad(tmp_path, kind)
    outcome = load_for_start(path, vehicle_id="v", vehicle_digest="d", now_wall_ns=time.time_ns())
    assert not outcome.usable
    assert outcome.set_aside_as is not None and os.path.lexists(outcome.set_aside_as)
    assert not os.path.lexists(path)  # the next save writes a regular file there


@pytest.mark.parametrize("kind", KINDS)
def test_state_show_and_replay_are_one_line(tmp_path, kind, capsys):
    path = _bad(tmp_path, kind)
    assert main(["state", "show", "--state-file", str(path)]) == 1
    out = capsys.readouterr()
    assert VERDICT[kind].value in out.out and "Traceback" not in out.err
    log = tmp_path / "x.log"
    log.write_text("(1700000000.000000) can0 100#0000000000000000\n")
    code = main(["replay", str(log), "--state-file", str(path), "--out", str(tmp_path / "r.csv")])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: state file") and err.count("\n") == 1


@pytest.mark.parametrize("kind", KINDS)
def test_run_starts_cold_and_exits_0(tmp_path, kind, capsys, monkeypatch):
    # `run` exited 1 with the file left in place: under Restart=on-failure, a loop for ever.
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    path = _bad(tmp_path, kind)
    code = main(
        [
            "run",
            "--interface",
            "virtual",
            "--channel",
            f"bad-state-{kind[:4]}",
            "--duration",
            "0.3",
            "--state-file",
            str(path),
        ]
    )
    assert code == 0
    assert not os.path.lexists(path)  # moved aside: the next save writes a regular file
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith("state.json.")]


def test_sequence_wraps_at_int64(tmp_path, vehicle, hot_state):
    path = tmp_path / "state.json"
    write_atomic(path, encode(stored(vehicle, hot_state, seq=INT64_MAX)))
    p = StatePersistence(
        path,
        Model(vehicle.thermal),
        vehicle_id=vehicle.id,
        vehicle_digest=vehicle.digest,
        background=False,
    )
    assert p.load(time.time_ns()).usable
    for expected in (1, 2):  # was: 2**63 (and on), then rejected as corrupt
        p.tick(expected * 10**11, time.time_ns(), hot_state, 293.15)
        d = read_state(
            path, vehicle_id=vehicle.id, vehicle_digest=vehicle.digest, now_wall_ns=time.time_ns()
        )
        assert d.status is LoadStatus.OK and d.stored.sequence == expected
    assert next_sequence(INT64_MAX - 1) == INT64_MAX
    assert next_sequence(INT64_MAX) == 1


def test_a_regular_file_behind_a_symlink_is_still_read(tmp_path, vehicle):
    real = tmp_path / "real.json"
    write_atomic(real, encode(stored(vehicle, State.uniform(330.0))))
    link = tmp_path / "state.json"
    link.symlink_to(real)
    d = read_state(link, vehicle_id=vehicle.id, vehicle_digest=vehicle.digest, now_wall_ns=None)
    assert d.status is LoadStatus.OK
