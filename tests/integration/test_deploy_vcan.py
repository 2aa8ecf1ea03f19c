"""Deployment end to end on real SocketCAN (inside ../shared/vcan/run-in-vcan.sh).

The wheel is built from a copy of the sources and installed into a fresh virtual environment;
its ``vtms-ecu`` runs ``doctor`` on vcan0 and then the service under a NOTIFY_SOCKET listener
that speaks the sd_notify datagram protocol, as systemd would: READY=1, WATCHDOG=1 at the rate
WATCHDOG_USEC asks for, STOPPING=1 on SIGTERM. The guest has no network, so everything is
offline: the wheel comes from the setuptools build hook (what ``pip wheel --no-deps
--no-build-isolation`` calls) with this environment's setuptools, and pip installs it into the
fresh environment with ``--no-deps --no-index``; the dependencies come from this environment's
site-packages through a ``.pth`` line (``--system-site-packages`` would not do: it exposes the
base interpreter's packages, not this virtual environment's).
"""

from __future__ import annotations

import importlib.util
import itertools
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import sysconfig
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path

import pytest

pytestmark = [
    pytest.mark.vcan,
    pytest.mark.skipif(os.environ.get("VCAN_GUEST") != "1", reason="needs the vcan guest"),
]

REPO = Path(__file__).resolve().parents[2]
CHANNEL = "vcan0"
# The guest is slow at syscalls; these bound waits that normally take a second or two.
START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 10.0
WATCHDOG_USEC = 1_000_000  # what systemd passes for WatchdogSec=1s


def installed_env(**extra: str) -> dict[str, str]:
    """The environment for the installed program: no PYTHONPATH (it would shadow the wheel)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH" and not k.startswith("VTMS_")}
    env.update(extra)
    return env


def _load_harness():
    path = REPO / "tests" / "deploy" / "sd_notify_harness.py"
    spec = importlib.util.spec_from_file_location("sd_notify_harness", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


NotifyListener = _load_harness().NotifyListener


# --- the installed wheel ---------------------------------------------------------------------


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """bin/ of a fresh virtual environment holding the wheel built from this checkout."""
    work = tmp_path_factory.mktemp("deploy")
    source = work / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, source / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    shutil.copytree(REPO / "src", source / "src", ignore=ignore)  # follows the DBC symlink
    shutil.copytree(REPO / "dbc", source / "dbc")
    dist = work / "dist"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    # The PEP 517 hook the project declares, called as `pip wheel --no-build-isolation` does,
    # without pip's start-up (seconds in the guest): offline, with this environment's setuptools.
    hook = "import sys, setuptools.build_meta as b; b.build_wheel(sys.argv[1])"
    subprocess.run([sys.executable, "-c", hook, str(dist)], check=True, cwd=source)
    (wheel,) = dist.glob("vtms_ecu-*.whl")

    venv = work / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    install = [*pip, "--python", str(python), "install", "--no-deps", "--no-index"]
    subprocess.run([*install, str(wheel)], check=True)
    # The same interpreter as this one, so the same site-packages layout (scheme "venv" is
    # what venv uses from Python 3.11 on, "posix_prefix" before).
    scheme = "venv" if "venv" in sysconfig.get_scheme_names() else "posix_prefix"
    site = Path(sysconfig.get_path("purelib", scheme, vars={"base": str(venv)}))
    assert site.is_dir(), site
    (site / "zz_host_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return venv / "bin"


def test_the_wheel_is_what_runs(installed: Path) -> None:
    where = subprocess.check_output(
        [str(installed / "python"), "-c", "import vtms_ecu; print(vtms_ecu.__file__)"],
        text=True,
        env=installed_env(),
    )
    assert Path(where.strip()).is_relative_to(installed.parent)
    dbc = subprocess.check_output(
        [
            str(installed / "python"),
            "-c",
            "import importlib.resources as r;"
            "print((r.files('vtms_ecu') / 'dbc' / 'vtms_ecu.dbc').is_file())",
        ],
        text=True,
        env=installed_env(),
    )
    assert dbc.strip() == "True"  # the packaged DBC is inside the wheel


def doctor(installed: Path, tmp_path: Path, channel: str) -> tuple[int, dict[str, dict]]:
    state = tmp_path / "state"
    state.mkdir(exist_ok=True)
    result = subprocess.run(
        [
            str(installed / "vtms-ecu"),
            "doctor",
            "--json",
            "--set",
            f"channel={channel}",
            "--set",
            f"state_file={state / 'state.json'}",
        ],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        env=installed_env(),
    )
    report = json.loads(result.stdout)
    return result.returncode, {c["name"]: c for c in report["checks"]}


def test_doctor_passes_on_vcan0(installed: Path, tmp_path: Path) -> None:
    code, checks = doctor(installed, tmp_path, CHANNEL)
    assert code == 0, checks
    assert checks["interface"]["status"] == "ok"
    assert checks["bus"]["detail"].startswith("virtual CAN")  # iproute2 was asked
    assert checks["bus-open"]["status"] == "ok"


@pytest.fixture
def spare_vcan() -> Iterator[str]:
    name = "vcan7"
    yield name
    subprocess.run(["ip", "link", "del", "dev", name], capture_output=True, check=False)


def test_doctor_sees_a_down_interface_and_can_up_fixes_it(
    installed: Path, tmp_path: Path, spare_vcan: str
) -> None:
    subprocess.run(["ip", "link", "add", "dev", spare_vcan, "type", "vcan"], check=True)
    code, checks = doctor(installed, tmp_path, spare_vcan)
    assert code == 4, checks
    assert "is down" in checks["interface"]["detail"]
    subprocess.run(["sh", str(REPO / "deploy" / "can-up.sh"), spare_vcan], check=True)
    code, checks = doctor(installed, tmp_path, spare_vcan)
    assert code == 0, checks


def test_can_up_creates_a_missing_vcan(tmp_path: Path, spare_vcan: str) -> None:
    out = subprocess.run(
        ["sh", str(REPO / "deploy" / "can-up.sh"), spare_vcan],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "UP" in out
    assert Path(f"/sys/class/net/{spare_vcan}/carrier").read_text().strip() == "1"


# --- the service under a notify socket -------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_service_notifies_ready_watchdog_and_stopping(installed: Path, tmp_path: Path) -> None:
    port = free_port()
    config = tmp_path / "vtms-ecu.toml"
    (tmp_path / "state").mkdir()
    config.write_text(
        f'interface = "socketcan"\nchannel = "{CHANNEL}"\n'
        f'state_file = "{tmp_path / "state" / "state.json"}"\n'
        f"metrics = true\nmetrics_port = {port}\n"
    )
    notify_socket = str(tmp_path / "notify.sock")
    env = installed_env(NOTIFY_SOCKET=notify_socket, WATCHDOG_USEC=str(WATCHDOG_USEC))
    with NotifyListener(tmp_path / "notify.sock") as listener:
        proc = subprocess.Popen(
            [str(installed / "vtms-ecu"), "run", "--config", str(config)],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
        )
        try:
            ready, _ = listener.wait_for("READY", START_TIMEOUT_S)
            assert ready[1] == proc.pid  # NotifyAccess=main: the main process must send
            pings = []
            for _ in range(4):
                ping, _ = listener.wait_for("WATCHDOG", 2 * WATCHDOG_USEC / 1e6)
                assert ping[1] == proc.pid
                pings.append(ping[0])
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=10) as r:
                metrics = r.read().decode()
            with socket.socket() as s:  # loopback only: another 127/8 address gets no answer
                assert s.connect_ex(("127.0.0.2", port)) != 0
            proc.send_signal(signal.SIGTERM)
            signalled = time.monotonic()
            stopping, _ = listener.wait_for("STOPPING", STOP_TIMEOUT_S)
            _, err = proc.communicate(timeout=STOP_TIMEOUT_S)
            exited = time.monotonic()
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    assert proc.returncode == 0, err.decode()[-2000:]
    assert stopping[1] == proc.pid
    watchdog_s = WATCHDOG_USEC / 1e6
    intervals = [b - a for a, b in itertools.pairwise(pings)]
    # Every ping comes before systemd's watchdog would fire, at the rate sd_watchdog_enabled()
    # asks for (half the period). Pings go out at ticks (0.1 s), so a nominal interval is
    # 0.5-0.6 s; the bounds leave room for the guest's one loaded CPU, and the lower one
    # still tells "every half period" from "every tick".
    assert max(intervals) < watchdog_s, intervals
    assert 0.4 * watchdog_s <= statistics.median(intervals) <= 0.8 * watchdog_s, intervals
    assert "vtms_ticks_total" in metrics
    shown = [round(i, 3) for i in intervals]
    print(f"watchdog intervals {shown} s; SIGTERM to exit {exited - signalled:.2f} s")
