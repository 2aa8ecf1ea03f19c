"""`vtms-ecu vehicle` and `vtms-ecu run` as separate processes on real SocketCAN (vcan0).

can-utils are the independent clients: ``candump`` records what is on the bus, ``cansend``
injects frames with a wrong CRC. Runs inside ../shared/vcan/run-in-vcan.sh (VCAN_GUEST=1).
"""

from __future__ import annotations

import itertools
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from vtms_ecu.canio.dbc import load_database

pytestmark = [
    pytest.mark.vcan,
    pytest.mark.skipif(os.environ.get("VCAN_GUEST") != "1", reason="needs run-in-vcan.sh"),
]

SRC = Path(__file__).resolve().parents[2] / "src"
CHANNEL = "vcan0"
#: Output frames to record: 3 s of each message at 100 ms.
N_OUTPUT_FRAMES = 60
#: EngineData at 2000 rpm with a CRC byte that is not the right one (that would be 0x1A).
BAD_CRC_FRAME = "0001401F2003FFFF"


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(SRC) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("NOTIFY_SOCKET", None)
    return env


class Proc:
    """A vtms-ecu process whose log lines are collected by a thread (never a full pipe)."""

    def __init__(self, *args: str) -> None:
        self.popen = subprocess.Popen(
            [sys.executable, "-m", "vtms_ecu.cli.main", *args],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=_env(),
        )
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.log: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.popen.stderr:
            self.lines.put(line)
        self.lines.put(None)

    def wait_for(self, marker: str, timeout_s: float = 60.0) -> str:
        """Block until a log line contains ``marker`` (the process tells it is there)."""
        while True:
            line = self.lines.get(timeout=timeout_s)
            if line is None:
                raise AssertionError(f"process ended before {marker!r}: {''.join(self.log)}")
            self.log.append(line)
            if marker in line:
                return line

    def stop(self, timeout_s: float = 5.0) -> int:
        self.popen.send_signal(signal.SIGTERM)
        code = self.popen.wait(timeout=timeout_s)
        self._reader.join(timeout=timeout_s)
        while (line := self.lines.get_nowait()) is not None:
            self.log.append(line)
        return code

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait()
        self._reader.join(timeout=5.0)
        self.popen.stderr.close()


def _candump(*filters: str, count: int) -> list[tuple[float, int, bytes]]:
    """``candump -L`` until ``count`` frames matched; (timestamp, id, data) each."""
    spec = ",".join([CHANNEL, *filters])
    out = subprocess.run(
        ["candump", "-L", "-n", str(count), spec],
        capture_output=True,
        text=True,
        timeout=30,
        check=True,
    ).stdout
    frames = []
    for line in out.splitlines():
        stamp, _iface, frame = line.split()
        can_id, data = frame.split("#")
        frames.append((float(stamp.strip("()")), int(can_id, 16), bytes.fromhex(data)))
    return frames


@pytest.fixture(scope="module")
def bus_session():
    """The daemon, then the vehicle, on vcan0; yields what candump saw while both ran."""
    db = load_database()
    t_start = time.monotonic()
    # As deployed: the loop under SCHED_FIFO (the guest runs as root).
    daemon = Proc("run", "--interface", "socketcan", "--channel", CHANNEL, "--rt-priority", "10")
    vehicle = None
    try:
        first = _candump("300:7FF", count=1)
        startup_s = time.monotonic() - t_start
        vehicle = Proc("vehicle", "--interface", "socketcan", "--channel", CHANNEL, "--speed", "5")
        vehicle.wait_for("vehicle_started")
        # The daemon leaves its start-up substitutes 2 s (recovery) after all inputs came.
        _candump("310:7FF", count=25)
        frames = _candump("300:7FF", "310:7FF", count=N_OUTPUT_FRAMES)
        # Three EngineData frames with a wrong CRC, between the vehicle's good ones.
        for _ in range(3):
            subprocess.run(["cansend", CHANNEL, f"100#{BAD_CRC_FRAME}"], check=True, timeout=10)
        _candump("300:7FF", count=5)  # let the daemon go on for half a second
        code = daemon.stop()
        vehicle_code = vehicle.stop()
    finally:
        for proc in (daemon, vehicle):
            if proc is not None:
                proc.kill()
    yield {
        "db": db,
        "first": first,
        "startup_s": startup_s,
        "frames": frames,
        "code": code,
        "log": "".join(daemon.log),
        "vehicle_code": vehicle_code,
    }


def test_outputs_every_100_ms(bus_session) -> None:
    frames = bus_session["frames"]
    db = bus_session["db"]
    for name in ("VirtualTemps", "VirtualTempStatus"):
        frame_id = db.get_message_by_name(name).frame_id
        stamps = [t for t, i, _ in frames if i == frame_id]
        assert len(stamps) >= N_OUTPUT_FRAMES // 2 - 1
        periods_ms = [1e3 * (b - a) for a, b in itertools.pairwise(stamps)]
        shown = " ".join(f"{p:.0f}" for p in periods_ms)
        # Absolute deadlines: no drift, whatever the load (1 % is 30 ms over the 3 s record,
        # far more than the timestamps' resolution and far less than one cycle).
        mean_ms = (stamps[-1] - stamps[0]) * 1e3 / (len(stamps) - 1)
        assert 99.0 <= mean_ms <= 101.0, shown
        periods_ms.sort()
        assert 98.0 <= periods_ms[len(periods_ms) // 2] <= 102.0, shown
        # The contract: the DBC cycle time +-10 %. The UML guest has one virtual CPU (shared
        # with the vehicle process and candump) and is itself a process on a host shared
        # with other work: when the host is loaded it loses the CPU for tens of ms, and a
        # frame comes late (the next one is on time again: absolute deadlines). So three
        # periods in four here; the jitter target itself (p99 <= 2 ms) is measured on the
        # host by `vtms-ecu bench service`.
        within = sum(90.0 <= p <= 110.0 for p in periods_ms)
        assert within >= 0.75 * len(periods_ms), shown


def test_outputs_decode_to_sane_values(bus_session) -> None:
    db = bus_session["db"]
    temps = db.get_message_by_name("VirtualTemps")
    status = db.get_message_by_name("VirtualTempStatus")
    seen = {temps.frame_id: 0, status.frame_id: 0}
    for _, frame_id, data in bus_session["frames"]:
        values = db.decode_message(frame_id, data, decode_choices=False)
        seen[frame_id] += 1
        if frame_id == temps.frame_id:
            # A cold start at 20 degC a few seconds ago: warm-up has only begun.
            assert 0.0 < values["CoolantTempEngineOutModel"] < 60.0
            assert 0.0 < values["StagnantCoolantTemp"] < 80.0
            assert values["ValveBridgeTemp"] >= values["StagnantCoolantTemp"] - 1.0
            assert 0.0 < values["OilTempModel"] < 60.0
        else:
            # Normal with the vehicle on the bus; degraded only with an active fault to say why
            # (a deadline missed while the guest lost its CPU: LoopOverrun).
            assert values["ServiceMode"] == 1 or (
                values["ServiceMode"] == 2 and values["FaultFlags"] != 0
            ), str(values)
            expected_qual = {1: 0, 2: 1}[values["ServiceMode"]]
            assert values["ValveBridgeTempQual"] == expected_qual, str(values)
            assert 0.0 <= values["LoopLag"] < 50.0
    assert all(n > 0 for n in seen.values())
    last = db.decode_message(status.frame_id, bus_session["frames"][-1][2], decode_choices=False)
    if bus_session["frames"][-1][1] == status.frame_id:
        assert last["ServiceMode"] == 1


def test_first_frame_soon_after_start(bus_session) -> None:
    # The target is 2 s on the target machine; the guest's syscalls are 10-30x slower and
    # it boots two Python processes on one CPU, hence the wider margin here.
    assert bus_session["startup_s"] < 6.0


def test_wrong_crc_frames_ignored_and_counted(bus_session) -> None:
    log = bus_session["log"]
    assert "frame_rejected message=EngineData status=wrong_crc" in log
    stopped = [line for line in log.splitlines() if " stopped " in line]
    assert stopped, log
    assert "rx.EngineData.wrong_crc=3" in stopped[-1]


def test_sigterm_ends_daemon_and_vehicle_cleanly(bus_session) -> None:
    assert bus_session["code"] == 0, bus_session["log"]
    assert bus_session["vehicle_code"] == 0
