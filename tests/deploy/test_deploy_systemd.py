"""The systemd unit, its metrics drop-in, the sysusers file and the bus bring-up files."""

from __future__ import annotations

import configparser
import shutil
import subprocess
from pathlib import Path

import pytest

from vtms_ecu.config import load_config

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
UNIT = DEPLOY / "systemd" / "vtms-ecu.service"
DROPIN = DEPLOY / "systemd" / "vtms-ecu.service.d" / "metrics.conf"
SYSTEM_UNITS = Path("/usr/lib/systemd/system")
ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(
    ANALYZE is None or not SYSTEM_UNITS.is_dir(),
    reason="systemd-analyze not installed (apt-get install systemd)",
)


def directives(path: Path) -> dict[str, list[str]]:
    """'Section.Key' -> every value assigned to it (systemd allows repeated keys)."""
    out: dict[str, list[str]] = {}
    section = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.setdefault(f"{section}.{key.strip()}", []).append(value.strip())
    return out


def fake_root(tmp_path: Path, unit_text: str, dropin_text: str | None) -> Path:
    """A file system root with the host's system units, the unit and a stub program.

    ``verify`` checks that ExecStart's program exists; the real one is installed by pip
    on a controller, so a stub stands in for it at the same path.
    """
    root = tmp_path / "root"
    shutil.copytree(SYSTEM_UNITS, root / "usr/lib/systemd/system", symlinks=True)
    program = root / "opt/vtms-ecu/bin/vtms-ecu"
    program.parent.mkdir(parents=True)
    program.write_text("#!/bin/sh\nexit 0\n")
    program.chmod(0o755)
    units = root / "etc/systemd/system"
    units.mkdir(parents=True)
    (units / UNIT.name).write_text(unit_text)
    if dropin_text is not None:
        (units / f"{UNIT.name}.d").mkdir()
        (units / f"{UNIT.name}.d" / DROPIN.name).write_text(dropin_text)
    return root


def analyze(root: Path, *args: str) -> subprocess.CompletedProcess[str]:
    assert ANALYZE is not None
    return subprocess.run(
        [ANALYZE, *args, f"--root={root}", UNIT.name],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


@needs_analyze
@pytest.mark.parametrize("with_dropin", [False, True], ids=["unit", "unit+metrics"])
def test_systemd_analyze_verify_passes_without_a_warning(tmp_path: Path, with_dropin) -> None:
    root = fake_root(tmp_path, UNIT.read_text(), DROPIN.read_text() if with_dropin else None)
    result = analyze(root, "verify", "--man=no")
    assert result.returncode == 0, result.stderr
    assert result.stdout + result.stderr == ""


@needs_analyze
def test_verify_catches_a_broken_drop_in(tmp_path: Path) -> None:
    # The harness must see drop-ins and report bad lines, or the test above proves nothing.
    root = fake_root(tmp_path, UNIT.read_text(), "[Service]\nRestrictAddressFamilies=AF_INETT\n")
    result = analyze(root, "verify", "--man=no")
    assert "AF_INETT" in result.stdout + result.stderr


@needs_analyze
def test_security_exposure_is_low(tmp_path: Path) -> None:
    root = fake_root(tmp_path, UNIT.read_text(), None)
    result = analyze(root, "security", "--offline=yes", "--no-pager")
    assert result.returncode == 0, result.stderr
    line = next(x for x in result.stdout.splitlines() if "Overall exposure level" in x)
    exposure = float(line.split(":", 1)[1].split()[0])
    assert exposure <= 2.0, line  # systemd rates < 2 "OK"; the default for a service is 9.6


def test_unit_is_a_watched_notify_service_with_a_state_directory() -> None:
    d = directives(UNIT)
    assert d["Service.Type"] == ["notify"]
    assert d["Service.Restart"] == ["on-failure"]
    assert d["Service.WatchdogSec"] == ["5s"]
    assert d["Service.StateDirectory"] == ["vtms-ecu"]
    # A crash loop stops: 5 failed starts within 5 min (RestartSec=2s) leave the unit failed.
    assert d["Unit.StartLimitIntervalSec"] == ["300"]
    assert d["Unit.StartLimitBurst"] == ["5"]
    assert d["Service.User"] == ["vtms-ecu"]
    exec_start = d["Service.ExecStart"][0].split()
    assert exec_start[1:] == ["run", "--config", "/etc/vtms-ecu/vtms-ecu.toml"]


def test_unit_bounds_memory_and_tasks() -> None:
    d = directives(UNIT)
    assert d["Service.MemoryMax"] == ["256M"]
    assert d["Service.MemorySwapMax"] == ["0"]
    assert d["Service.TasksMax"] == ["32"]


def test_unit_hardening() -> None:
    d = directives(UNIT)
    for key in ("NoNewPrivileges", "ProtectHome", "PrivateTmp", "PrivateDevices"):
        assert d[f"Service.{key}"] == ["yes"], key
    assert d["Service.ProtectSystem"] == ["strict"]
    assert d["Service.CapabilityBoundingSet"] == [""]
    assert d["Service.RestrictAddressFamilies"] == ["AF_CAN AF_UNIX"]
    assert d["Service.IPAddressDeny"] == ["any"]


def test_metrics_dropin_adds_loopback_inet_and_switches_metrics_on() -> None:
    d = directives(DROPIN)
    assert d["Service.RestrictAddressFamilies"] == ["AF_INET"]
    assert d["Service.IPAddressAllow"] == ["localhost"]
    env = dict(item.split("=", 1) for item in d["Service.Environment"])
    config = load_config(env=env)
    assert config.metrics is True
    assert config.sources["metrics"] == "env:VTMS_METRICS"


def test_sysusers_file_creates_the_unit_user() -> None:
    lines = [
        x.split()
        for x in (DEPLOY / "sysusers.d" / "vtms-ecu.conf").read_text().splitlines()
        if x.strip() and not x.startswith("#")
    ]
    assert [(x[0], x[1]) for x in lines] == [("u", directives(UNIT)["Service.User"][0])]


def network_file(name: str) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=True)
    parser.optionxform = str  # type: ignore[assignment,method-assign]  # keys are case-sensitive
    parser.read_string((DEPLOY / "network" / name).read_text())
    return parser


def test_networkd_vcan0_is_a_vcan_netdev_brought_up() -> None:
    netdev = network_file("80-vcan0.netdev")
    assert netdev["NetDev"]["Kind"] == "vcan"
    assert network_file("80-vcan0.network")["Match"]["Name"] == netdev["NetDev"]["Name"]


def test_networkd_can0_bitrate_matches_the_default_and_restarts_after_bus_off() -> None:
    can0 = network_file("80-can0.network")
    assert can0["Match"]["Name"] == "can0"
    assert int(can0["CAN"]["BitRate"]) == load_config(env={}).bitrate
    assert can0["CAN"]["RestartSec"] == "100ms"


def test_bring_up_script_is_valid_posix_shell() -> None:
    script = DEPLOY / "can-up.sh"
    assert script.stat().st_mode & 0o111
    subprocess.run(["sh", "-n", str(script)], check=True)
    usage = subprocess.run(["sh", str(script)], capture_output=True, text=True, check=False)
    assert usage.returncode != 0
    assert "usage" in usage.stderr


NETWORKD = next(
    (
        p
        for p in (Path("/usr/lib/systemd/systemd-networkd"), Path("/lib/systemd/systemd-networkd"))
        if p.is_file()
    ),
    None,
)


@pytest.mark.skipif(NETWORKD is None, reason="systemd-networkd not installed")
@pytest.mark.parametrize("name", ["80-vcan0.netdev", "80-vcan0.network", "80-can0.network"])
def test_networkd_knows_every_key(name: str) -> None:
    # networkd has no offline verifier; its parser's key table holds each "Section.Key" as a
    # NUL-terminated string, so a misspelt key (which networkd would ignore) is caught here.
    assert NETWORKD is not None
    binary = NETWORKD.read_bytes()
    keys = [k for k in directives(DEPLOY / "network" / name) if k.split(".")[0]]
    assert keys
    unknown = [k for k in keys if b"\0" + k.encode() + b"\0" not in binary]
    assert unknown == []
    if name.endswith(".netdev"):
        assert b"\0vcan\0" in binary  # a netdev kind networkd can create
