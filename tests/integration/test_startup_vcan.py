"""Start-up on real SocketCAN (vcan0): the service first, the vehicle 2 s later, then a
SIGKILL and a restart while the engine runs, as ``Restart=on-failure`` does it.

can-utils are the independent clients: ``canplayer`` replays the vehicle's E2E-protected
input frames (written here as a candump log: 2000 rpm, 8 bar, 80 km/h, coolant 88 degC) with
their timing, ``candump`` records what the service publishes. Runs inside
../shared/vcan/run-in-vcan.sh (VCAN_GUEST=1).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from vtms_ecu.canio.codec import make_encoder
from vtms_ecu.canio.dbc import INPUT_MESSAGES, load_database
from vtms_ecu.canio.faults import FaultFlag, ServiceMode

pytestmark = [
    pytest.mark.vcan,
    pytest.mark.skipif(os.environ.get("VCAN_GUEST") != "1", reason="needs run-in-vcan.sh"),
]

SRC = Path(__file__).resolve().parents[2] / "src"
PACKAGED_VEHICLE = SRC / "vtms_ecu" / "vehicles" / "peugeot_3008_hybrid4.toml"
CHANNEL = "vcan0"
VEHICLE_S = 75.0
STEADY = {
    "EngineData": {"EngineSpeed": 2000.0, "BMEP": 8.0, "EngineRunning": 1},
    "VehicleData": {"VehicleSpeed": 80.0, "AmbientTemp": 20.0},
    "CoolantData": {"CoolantTempEngineOut": 88.0, "CoolantPumpDuty": 127.5, "FanDuty": 0.0},
}


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("NOTIFY_SOCKET", None)
    return env


def _vehicle_log(db, path: Path) -> None:
    """The vehicle's frames as a candump log for canplayer, each message at its cycle."""
    encoders = {name: make_encoder(db, name) for name in INPUT_MESSAGES}
    cycles_ms = {name: int(db.get_message_by_name(name).cycle_time) for name in INPUT_MESSAGES}
    lines = []
    for t_ms in range(round(VEHICLE_S * 1000)):
        for name in INPUT_MESSAGES:
            if t_ms % cycles_ms[name] == 0:
                enc = encoders[name]
                data = bytes(enc.encode(STEADY[name])).hex().upper()
                lines.append(f"({1000 + t_ms / 1000:.6f}) {CHANNEL} {enc.frame_id:03X}#{data}")
    path.write_text("\n".join(lines) + "\n")


def _vehicle_file(path: Path) -> Path:
    """The packaged vehicle with sigma limits ~25 % above the uncalibrated model's own sigma
    at this point (as in tests/service/test_start_orders.py): what is measured is the start."""
    text = PACKAGED_VEHICLE.read_text(encoding="utf-8")
    limits = "[uncertainty.limits_K]\n"
    head, _, tail = text.partition(limits)
    _old, _, rest = tail.partition("\n\n")
    new = "stagnant_coolant = 2.2\nvalve_bridge = 44.0\ncoolant_engine_out_model = 3.5\noil = 4.0"
    path.write_text(head + limits + new + "\n\n" + rest, encoding="utf-8")
    return path


def _daemon(state: Path, log: Path) -> subprocess.Popen[bytes]:
    vehicle = _vehicle_file(state.parent / "vehicle.toml")
    cmd = [sys.executable, "-m", "vtms_ecu.cli.main", "run", "--interface", "socketcan",
           "--channel", CHANNEL, "--state-file", str(state), "--save-period", "1",
           "--vehicle", str(vehicle)]  # fmt: skip
    with log.open("wb") as err:  # the child keeps its own descriptor
        return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=_env())


def _wait_for(log: Path, marker: str, timeout_s: float = 60.0) -> None:
    end = time.monotonic() + timeout_s
    while marker not in log.read_text(errors="replace"):
        if time.monotonic() > end:
            raise AssertionError(f"no {marker!r} in {log.read_text()[-2000:]}")
        time.sleep(0.05)  # polling a log file the process writes: no behaviour waited for


def _statuses(db, dump: Path) -> list[tuple[float, ServiceMode, FaultFlag, tuple[int, ...]]]:
    msg = db.get_message_by_name("VirtualTempStatus")
    out = []
    for line in dump.read_text().splitlines():
        stamp, _iface, frame = line.split()
        can_id, data = frame.split("#")
        if int(can_id, 16) != msg.frame_id:
            continue
        s = db.decode_message(msg.frame_id, bytes.fromhex(data), decode_choices=False)
        quals = tuple(
            int(s[q])
            for q in (
                "StagnantCoolantTempQual",
                "ValveBridgeTempQual",
                "CoolantTempEngineOutModelQual",
            )
        )
        out.append(
            (
                float(stamp.strip("()")),
                ServiceMode(int(s["ServiceMode"])),
                FaultFlag(int(s["FaultFlags"])),
                quals,
            )
        )
    return out


def test_service_first_then_vehicle_then_a_restart_while_driving(tmp_path) -> None:
    db = load_database()
    log_file = tmp_path / "vehicle.log"
    _vehicle_log(db, log_file)
    state = tmp_path / "state.json"
    first_log, second_log = tmp_path / "first.log", tmp_path / "second.log"
    dump = tmp_path / "dump.log"
    status_id = db.get_message_by_name("VirtualTempStatus").frame_id
    with dump.open("wb") as out:
        candump = subprocess.Popen(["candump", "-L", f"{CHANNEL},{status_id:03X}:7FF"], stdout=out)
    procs: list[subprocess.Popen[bytes]] = [candump]
    try:
        first = _daemon(state, first_log)
        procs.append(first)
        _wait_for(first_log, "ready")
        time.sleep(2.0)  # the stimulus: the vehicle wakes 2 s after the service
        vehicle_t = time.time()
        procs.append(subprocess.Popen(["canplayer", "-I", str(log_file)]))
        time.sleep(40.0)  # the drive the first process sees
        kill_t = time.time()
        first.send_signal(signal.SIGKILL)
        first.wait()
        second = _daemon(state, second_log)  # systemd restarts it at once
        procs.append(second)
        _wait_for(second_log, "ready")
        time.sleep(8.0)
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    statuses = _statuses(db, dump)
    before_kill = [s for s in statuses if s[0] < kill_t]
    after_kill = [s for s in statuses if s[0] > kill_t]
    # Before the vehicle: INIT, nothing available. Then Degraded within 1 s of its first
    # frames (the coolant's second frame 100 ms later, the next tick), Valid within 30 s.
    assert all(
        s[1] is ServiceMode.INIT and s[3] == (3, 3, 3) for s in before_kill if s[0] < vehicle_t
    )
    started = next(s[0] for s in before_kill if s[1] is not ServiceMode.INIT)
    assert started - vehicle_t <= 1.0, started - vehicle_t
    valid = next(s[0] for s in before_kill if s[3] == (0, 0, 0))
    assert valid - vehicle_t <= 30.0, valid - vehicle_t
    # After the restart: INIT for at most a second from the new process's first frame, a
    # warm start from the file, no untrusted restore.
    back = after_kill[0][0]
    resumed = next(s[0] for s in after_kill if s[1] is not ServiceMode.INIT)
    assert resumed - back <= 1.0, resumed - back
    assert "start: warm" in second_log.read_text()
    assert not any(s[2] & FaultFlag.RESTORED_STATE_UNTRUSTED for s in after_kill)
    print(  # the figures of this run, for the record (pytest -s)
        f"vehicle->degraded {started - vehicle_t:.2f} s, ->valid {valid - vehicle_t:.1f} s; "
        f"kill->first frame {back - kill_t:.2f} s, INIT after restart {resumed - back:.2f} s"
    )
