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

from vtms_ecu.canio.dbc import e2e_data_id, load_database
from vtms_ecu.canio.e2e import E2EChecker, E2EStatus

pytestmark = [
    pytest.mark.vcan,
    pytest.mark.skipif(os.environ.get("VCAN_GUEST") != "1", reason="needs run-in-vcan.sh"),
]

SRC = Path(__file__).resolve().parents[2] / "src"
CHANNEL = "vcan0"
#: Output messages, and the frames to record: 3 s of each message at 100 ms.
OUTPUTS = ("VirtualTemps", "VirtualTempStatus", "VirtualTempSigma")
N_OUTPUT_FRAMES = 30 * len(OUTPUTS)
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
    """The vehicle, then the daemon, on vcan0; yields what candump saw while both ran."""
    db = load_database()
    # The vehicle first (90 km/h: after the hybrid's engine stop in the first seconds of the
    # cycle the engine runs steadily), so that the daemon finds its inputs when it starts.
    vehicle = Proc(
        "vehicle", "--interface", "socketcan", "--channel", CHANNEL,
        "--cycle", "constant:90:3600",
    )  # fmt: skip
    daemon = None
    try:
        vehicle.wait_for("vehicle_started")
        t_start = time.monotonic()
        # As deployed: the loop under SCHED_FIFO (the guest runs as root).
        daemon = Proc(
            "run", "--interface", "socketcan", "--channel", CHANNEL, "--rt-priority", "10"
        )
        first = _candump("300:7FF", count=1)
        startup_s = time.monotonic() - t_start
        # Past the engine stop early in the cycle and the 2 s recovery after it.
        _candump("310:7FF", count=50)
        frames = _candump("300:7FF", "310:7FF", "320:7FF", count=N_OUTPUT_FRAMES)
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


def _periods_ms(stamps: list[float]) -> list[float]:
    return [1e3 * (b - a) for a, b in itertools.pairwise(stamps)]


def test_outputs_every_100_ms(bus_session) -> None:
    frames = bus_session["frames"]
    db = bus_session["db"]
    for name in OUTPUTS:
        frame_id = db.get_message_by_name(name).frame_id
        stamps = [t for t, i, _ in frames if i == frame_id]
        assert len(stamps) >= N_OUTPUT_FRAMES // len(OUTPUTS) - 1
        periods = _periods_ms(stamps)
        shown = " ".join(f"{p:.0f}" for p in periods)
        # The contract: the DBC cycle time +-10 %. The UML guest has one virtual CPU (shared
        # with the vehicle process and candump) and is itself a process on a host shared with
        # other work: on a loaded host (load average 6-16 on 2 cores while this was written)
        # it loses the CPU for tens, at times hundreds, of ms and frames come late (the next
        # ones are on time again: absolute deadlines). So here: the median period exact and
        # the mean within +-10 %; the per-period jitter (p99 <= 2 ms) is measured on the
        # host by `vtms-ecu bench service`.
        assert 98.0 <= sorted(periods)[len(periods) // 2] <= 102.0, shown
        mean_ms = (stamps[-1] - stamps[0]) * 1e3 / (len(stamps) - 1)
        assert 90.0 <= mean_ms <= 110.0, shown


def test_outputs_carry_valid_e2e_with_no_frame_lost(bus_session) -> None:
    db = bus_session["db"]
    for name in OUTPUTS:
        message = db.get_message_by_name(name)
        checker = E2EChecker(e2e_data_id(message), message.length)
        statuses = [
            checker.check(data) for _, frame_id, data in bus_session["frames"]
            if frame_id == message.frame_id
        ]  # fmt: skip
        assert statuses[0] is E2EStatus.INITIAL
        assert set(statuses[1:]) == {E2EStatus.OK}  # CRC right, counter +1 each frame


def test_outputs_decode_to_sane_values(bus_session) -> None:
    db = bus_session["db"]
    temps = db.get_message_by_name("VirtualTemps")
    status = db.get_message_by_name("VirtualTempStatus")
    sigma = db.get_message_by_name("VirtualTempSigma")
    seen = {temps.frame_id: 0, status.frame_id: 0, sigma.frame_id: 0}
    for _, frame_id, data in bus_session["frames"]:
        values = db.decode_message(frame_id, data, decode_choices=False)
        seen[frame_id] += 1
        if frame_id == temps.frame_id:
            # A cold start at 20 degC a few seconds ago: the warm-up has only begun.
            assert 0.0 < values["CoolantTempEngineOutModel"] < 60.0
            assert 0.0 < values["StagnantCoolantTemp"] < 80.0
            assert values["ValveBridgeTemp"] >= values["StagnantCoolantTemp"] - 1.0
            assert 0.0 < values["OilTempModel"] < 60.0
        elif frame_id == sigma.frame_id:
            # The model runs: every output has a sigma (not the raw NotAvailable 819.1 K), the
            # engine-out coolant, held by its sensor, a small one.
            assert all(0.0 < v <= 819.0 for k, v in values.items() if k.endswith("Sigma"))
            assert values["CoolantTempEngineOutModelSigma"] < 1.5
        else:
            # The mode and the qualifiers agree: Normal only with no fault, and then each
            # qualifier Valid or (its sigma above its limit) Degraded; never Valid otherwise.
            # (On a loaded host the guest may miss deadlines and inputs may time out: then
            # Degraded or Fallback with their reasons.)
            quals = [values[q] for q in ("StagnantCoolantTempQual", "ValveBridgeTempQual",
                                         "CoolantTempEngineOutModelQual",
                                         "OilTempModelQual")]  # fmt: skip
            normal = values["ServiceMode"] == 1
            assert set(quals) <= ({0, 1} if normal else {1, 2}), str(values)
            assert not normal or values["FaultFlags"] == 0, str(values)
            assert values["ServiceMode"] in (1, 2, 3), str(values)  # inputs came: not Init
            # Below one period: a tick later than that skips its deadline instead.
            assert 0.0 <= values["LoopLag"] < 100.0
    assert all(n > 0 for n in seen.values())


def test_first_frame_soon_after_start(bus_session) -> None:
    # The target is 2 s (measured on the host by `vtms-ecu bench service`: about 1 s). In the
    # guest every syscall of the imports is 10-30x slower, the vehicle process shares its one
    # CPU, and start-ups of 4-8 s were seen on a loaded host, 15.9 s once on an idle one: this
    # only catches a hang (the first frame's candump gives up after 30 s).
    assert bus_session["startup_s"] < 25.0


def test_wrong_crc_frames_ignored_and_counted(bus_session) -> None:
    log = bus_session["log"]
    assert "frame_rejected message=EngineData status=wrong_crc" in log
    stopped = [line for line in log.splitlines() if " stopped " in line]
    assert stopped, log
    assert "rx.EngineData.wrong_crc=3" in stopped[-1]


def test_sigterm_ends_daemon_and_vehicle_cleanly(bus_session) -> None:
    assert bus_session["code"] == 0, bus_session["log"]
    assert bus_session["vehicle_code"] == 0


def test_daemon_on_a_can_fd_socket_publishes_classic_frames(bus_session) -> None:
    # After the main session (vcan0 is free again). The contract frames stay 8-byte classic
    # frames on an FD-enabled socket: candump prints FD frames with '##'.
    daemon = Proc("run", "--interface", "socketcan", "--channel", CHANNEL, "--fd")
    try:
        daemon.wait_for(" ready ")
        out = subprocess.run(
            ["candump", "-L", "-n", "4", f"{CHANNEL},300:7FF,310:7FF"],
            capture_output=True, text=True, timeout=30, check=True,
        ).stdout  # fmt: skip
        assert daemon.stop() == 0
    finally:
        daemon.kill()
    frames = [line.split()[2] for line in out.splitlines()]
    assert len(frames) == 4
    assert all("##" not in f and len(f.split("#")[1]) == 16 for f in frames), frames


def test_monitor_shows_the_running_daemon(bus_session) -> None:
    # `vtms-ecu monitor` as a third process on the same bus (stdout a pipe: plain lines), a
    # frame with a wrong CRC injected on the output ID by cansend: counted, never shown.
    vehicle = Proc("vehicle", "--interface", "socketcan", "--channel", CHANNEL,
                   "--cycle", "constant:90:3600")  # fmt: skip
    daemon = None
    try:
        vehicle.wait_for("vehicle_started")
        daemon = Proc("run", "--interface", "socketcan", "--channel", CHANNEL)
        daemon.wait_for(" ready ")
        monitor = subprocess.Popen(
            [sys.executable, "-m", "vtms_ecu", "monitor", "--interface", "socketcan",
             "--channel", CHANNEL, "--interval", "0.5", "--duration", "6"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(),
        )  # fmt: skip
        first = monitor.stdout.readline()  # its bus is open: the first line is out
        subprocess.run(["cansend", CHANNEL, "300#00112233445566FF"], check=True, timeout=10)
        out, err = monitor.communicate(timeout=60)
        out = first + out
        assert monitor.returncode == 0, err
        assert daemon.stop() == 0
    finally:
        for proc in (daemon, vehicle):
            if proc is not None:
                proc.kill()
    lines = [line for line in out.splitlines() if line.startswith("t=")]
    assert len(lines) >= 4, out
    last = lines[-1]
    assert "mode=" in last and "mode=-" not in last, last  # the daemon's mode by its name
    for name in ("StagnantCoolantTemp", "ValveBridgeTemp", "CoolantTempEngineOutModel"):
        assert f"{name}=" in last and f"{name}=--" not in last, last
    assert "rejected=1" in last, last
