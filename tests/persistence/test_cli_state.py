"""`vtms-ecu state show|reset`."""

from __future__ import annotations

import json
import time

from vtms_ecu.cli.main import main
from vtms_ecu.persistence.fileformat import encode
from vtms_ecu.persistence.store import write_atomic

from .conftest import stored


def test_show_and_reset(tmp_path, vehicle, hot_state, capsys):
    path = tmp_path / "state.json"
    write_atomic(path, encode(stored(vehicle, hot_state, time.time_ns() - 3600 * 10**9)))
    assert main(["state", "show", "--state-file", str(path)]) == 0
    text = capsys.readouterr().out
    assert ": ok" in text and "valve_bridge" in text and "60 min ago" in text

    assert main(["state", "show", "--state-file", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["verdict"] == "ok" and set(doc["nodes_degC"]) >= {"oil", "valve_bridge"}
    # An hour of cool-down: the engine as a whole has lost heat, and no node is colder
    # than the ambient it cools toward (1e-3 K: the rounding of the printout).
    saved, now = doc["nodes_degC"], doc["now_after_cooldown_degC"]
    assert sum(now.values()) < sum(saved.values())
    assert min(now.values()) >= doc["ambient_degC"] - 1e-3

    assert main(["state", "reset", "--state-file", str(path)]) == 0
    assert "removed" in capsys.readouterr().out and not path.exists()
    assert main(["state", "reset", "--state-file", str(path)]) == 0
    assert main(["state", "show", "--state-file", str(path)]) == 1
    assert "missing" in capsys.readouterr().out


def test_show_of_a_bad_file_does_not_move_it(tmp_path, capsys):
    path = tmp_path / "state.json"
    path.write_bytes(b'{"format": "vtms_ecu.state", "vers')
    assert main(["state", "show", "--state-file", str(path)]) == 1
    assert "truncated" in capsys.readouterr().out and path.exists()


def test_no_state_file_configured_is_one_error_line(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("VTMS_STATE_FILE", raising=False)
    assert main(["state", "show"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1
