"""`vtms-ecu doctor` on the host: every failure class gives its own exit code.

The host kernel has no SocketCAN, so "interface up / down" on real vcan interfaces is tested
inside the vcan guest (tests/integration/test_deploy_vcan.py); here the bus is python-can's
``virtual`` interface and the socketcan checks meet real non-CAN interfaces.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

from vtms_ecu.cli import doctor
from vtms_ecu.cli.main import main
from vtms_ecu.config import FIELDS, load_config

REFERENCE_DBC = Path(__file__).resolve().parents[2] / "dbc" / "vtms_ecu.dbc"


@pytest.fixture(autouse=True)
def _no_vtms_environment(monkeypatch) -> None:
    for name in FIELDS:
        monkeypatch.delenv(f"VTMS_{name.upper()}", raising=False)
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)


def run_doctor(capsys, *settings: str) -> tuple[int, dict[str, dict]]:
    args = ["doctor", "--json"]
    for setting in settings:
        args += ["--set", setting]
    code = main(args)
    report = json.loads(capsys.readouterr().out)
    assert report["exit_code"] == code
    return code, {c["name"]: c for c in report["checks"]}


def healthy(tmp_path: Path) -> list[str]:
    return ["interface=virtual", "channel=doctor", f"state_file={tmp_path / 'state.json'}"]


def test_a_healthy_setup_passes(capsys, tmp_path: Path) -> None:
    code, checks = run_doctor(capsys, *healthy(tmp_path))
    assert code == doctor.EXIT_OK
    assert {c["status"] for c in checks.values()} <= {"ok", "warn"}
    assert set(checks) >= {"config", "bus-open", "dbc", "vehicle", "state-dir", "clock"}
    assert list(tmp_path.iterdir()) == []  # the write probe leaves nothing behind


def test_text_output_names_every_check(capsys, tmp_path: Path) -> None:
    args = [arg for setting in healthy(tmp_path) for arg in ("--set", setting)]
    assert main(["doctor", *args]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[-1] == "doctor: all checks passed"
    for name in ("config", "bus-open", "dbc", "vehicle", "state-dir", "clock"):
        assert f" {name} " in out


def test_invalid_configuration_exits_2(capsys, tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("bitrate = -1\n")
    code = main(["doctor", "--config", str(bad)])
    assert code == doctor.EXIT_CONFIG
    assert "bitrate" in capsys.readouterr().out


def test_missing_interface_exits_3(capsys, tmp_path: Path) -> None:
    if not doctor.SYS_CLASS_NET.is_dir():
        pytest.skip("no /sys/class/net")
    code, checks = run_doctor(capsys, *healthy(tmp_path), "interface=socketcan", "channel=nocan9")
    assert code == doctor.EXIT_INTERFACE_MISSING
    assert "no network interface 'nocan9'" in checks["interface"]["detail"]


def test_an_interface_that_is_not_can_exits_3(capsys, tmp_path: Path) -> None:
    if not (doctor.SYS_CLASS_NET / "lo").exists():
        pytest.skip("no loopback interface in /sys/class/net")
    code, checks = run_doctor(capsys, *healthy(tmp_path), "interface=socketcan", "channel=lo")
    assert code == doctor.EXIT_INTERFACE_MISSING
    assert "not a CAN interface" in checks["interface"]["detail"]


def test_unknown_python_can_interface_exits_3(capsys, tmp_path: Path) -> None:
    code, checks = run_doctor(capsys, *healthy(tmp_path), "interface=nosuchbackend")
    assert code == doctor.EXIT_INTERFACE_MISSING
    assert checks["bus-open"]["status"] == "fail"


def test_broken_dbc_exits_5(capsys, tmp_path: Path) -> None:
    dbc = tmp_path / "broken.dbc"
    # The contract DBC without its last output message: it parses, the contract check fails.
    text = REFERENCE_DBC.read_text()
    dbc.write_text(text.replace("VirtualTempStatus", "SomethingElse"))
    code, checks = run_doctor(capsys, *healthy(tmp_path), f"dbc={dbc}")
    assert code == doctor.EXIT_DBC
    assert "VirtualTempStatus" in checks["dbc"]["detail"]


def test_broken_vehicle_file_exits_6(capsys, tmp_path: Path) -> None:
    vehicle = tmp_path / "vehicle.toml"
    vehicle.write_text("this is = not [ toml\n")
    code, checks = run_doctor(capsys, *healthy(tmp_path), f"vehicle={vehicle}")
    assert code == doctor.EXIT_VEHICLE
    assert "not valid TOML" in checks["vehicle"]["detail"]


def test_missing_state_directory_exits_7(capsys, tmp_path: Path) -> None:
    code, checks = run_doctor(
        capsys, *healthy(tmp_path), f"state_file={tmp_path / 'absent' / 'state.json'}"
    )
    assert code == doctor.EXIT_STATE_DIR
    assert "does not exist" in checks["state-dir"]["detail"]


def test_unwritable_state_directory_exits_7(capsys, tmp_path: Path) -> None:
    # /proc refuses new files even to root (file modes would not stop root).
    code, checks = run_doctor(capsys, *healthy(tmp_path), "state_file=/proc/state.json")
    assert code == doctor.EXIT_STATE_DIR
    assert "not writable" in checks["state-dir"]["detail"]


def test_systemd_state_directory_is_checked_without_a_state_file(tmp_path, monkeypatch) -> None:
    config = load_config(env={})
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "gone"))
    assert doctor.check_state_dir(config).code == doctor.EXIT_STATE_DIR
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path))
    assert doctor.check_state_dir(config).status == "ok"


def test_clock_before_2024_fails() -> None:
    checks = doctor.check_clock(load_config(env={}), now_s=86_400.0)
    assert [c.code for c in checks] == [doctor.EXIT_CLOCK]
    assert "1970-01-02" in checks[0].detail


def test_clock_behind_the_last_save_fails(tmp_path: Path) -> None:
    state = tmp_path / "state.json"
    state.write_text("{}")
    later = time.time() + 3600.0
    os.utime(state, (later, later))
    config = load_config(env={}, cli={"state_file": str(state)})
    checks = doctor.check_clock(config)
    assert [c.code for c in checks] == [doctor.EXIT_CLOCK]
    assert "behind the state file" in checks[0].detail


def test_coarse_monotonic_clock_fails() -> None:
    checks = doctor.check_clock(load_config(env={}), monotonic_resolution_s=0.015)
    assert [c.code for c in checks] == [doctor.EXIT_CLOCK]


def test_first_failing_class_decides_the_exit_code(capsys, tmp_path: Path) -> None:
    vehicle = tmp_path / "vehicle.toml"
    vehicle.write_text("x = [\n")
    code, checks = run_doctor(
        capsys, *healthy(tmp_path), f"vehicle={vehicle}", "state_file=/proc/state.json"
    )
    assert checks["vehicle"]["status"] == checks["state-dir"]["status"] == "fail"
    assert code == doctor.EXIT_VEHICLE


# iproute2's `ip -details -json link show` for a real controller (the keys the check reads).
def can_link(state: str = "ERROR-ACTIVE", bitrate: int = 500_000, restart_ms: int = 100) -> dict:
    return {
        "ifname": "can0",
        "linkinfo": {
            "info_kind": "can",
            "info_data": {
                "state": state,
                "restart_ms": restart_ms,
                "bittiming": {"bitrate": bitrate, "sample_point": "0.875"},
            },
        },
    }


def test_can_link_as_configured_passes() -> None:
    checks = doctor.check_can_details(can_link(), load_config(env={}))
    assert [c.status for c in checks] == ["ok", "ok", "ok"]


@pytest.mark.parametrize(
    ("link", "name"),
    [
        (can_link(bitrate=250_000), "bitrate"),
        (can_link(state="BUS-OFF"), "bus"),
        (can_link(state="STOPPED"), "bus"),
    ],
)
def test_can_link_problems_are_interface_failures(link, name) -> None:
    checks = {c.name: c for c in doctor.check_can_details(link, load_config(env={}))}
    assert checks[name].code == doctor.EXIT_INTERFACE_DOWN
    assert doctor.exit_code(list(checks.values())) == doctor.EXIT_INTERFACE_DOWN


def test_can_link_without_bus_off_restart_is_a_warning() -> None:
    checks = {c.name: c for c in doctor.check_can_details(can_link(restart_ms=0), load_config())}
    assert checks["restart"].status == "warn"
    assert doctor.exit_code(list(checks.values())) == doctor.EXIT_OK
