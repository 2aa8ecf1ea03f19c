"""`vtms-ecu replay --to-bus` onto real SocketCAN (vcan0), watched by can-utils' candump.

Runs inside ../shared/vcan/run-in-vcan.sh (VCAN_GUEST=1). candump is the independent client: it
records what the paced replay put on the bus; the recording is read back with our reader.
"""

from __future__ import annotations

import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.recordings import Frame, read_frames, table_frames, write_log

pytestmark = [
    pytest.mark.vcan,
    pytest.mark.skipif(os.environ.get("VCAN_GUEST") != "1", reason="needs run-in-vcan.sh"),
]

SRC = Path(__file__).resolve().parents[2] / "src"
CHANNEL = "vcan0"
START_MARK, END_MARK = "7FF", "7FE"


class Candump:
    """``candump -L vcan0`` with its lines collected by a thread."""

    def __init__(self) -> None:
        self.popen = subprocess.Popen(["candump", "-L", CHANNEL], stdout=subprocess.PIPE, text=True)
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.seen: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.popen.stdout:
            self.lines.put(line)
        self.lines.put(None)

    def sync(self, mark: str) -> None:
        """Send marker frames until candump shows one: it is listening (no blind sleep)."""
        for _ in range(100):
            subprocess.run(["cansend", CHANNEL, f"{mark}#00"], check=True)
            try:
                while (line := self.lines.get(timeout=0.1)) is not None:
                    self.seen.append(line)
                    if f" {mark}#" in line:
                        return
            except queue.Empty:
                continue
        raise AssertionError(f"candump never showed {mark}")

    def stop(self) -> None:
        self.popen.send_signal(signal.SIGINT)
        self.popen.wait(timeout=5)
        self._reader.join(timeout=5)
        self.popen.stdout.close()


@pytest.mark.skipif(shutil.which("candump") is None, reason="can-utils not installed")
def test_paced_replay_onto_vcan0_as_candump_sees_it(tmp_path):
    t = np.arange(0, 3.0, 1.0)
    table = pd.DataFrame(
        {
            "time_s": t,
            "engine_speed_rpm": 1500.0,
            "bmep_bar": 5.0,
            "vehicle_speed_kmh": 50.0,
            "ambient_temp_degC": 20.0,
            "coolant_engine_out_degC": 60.0,
        }
    )
    frames = table_frames(table, load_database())  # 2 s: 101 + 21 + 21 frames
    log = tmp_path / "drive.blf"
    write_log(log, frames)
    dump = Candump()
    try:
        dump.sync(START_MARK)
        env = dict(os.environ, PYTHONPATH=str(SRC) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        done = subprocess.run(
            [
                sys.executable,
                "-m",
                "vtms_ecu.cli.main",
                "replay",
                str(log),
                "--to-bus",
                "--interface",
                "socketcan",
                "--channel",
                CHANNEL,
                "--speed",
                "2",
            ],
            capture_output=True,
            text=True,
            env=env,
            timeout=60,
            check=False,
        )
        assert done.returncode == 0, done.stderr
        dump.sync(END_MARK)
    finally:
        dump.stop()
    lines = "".join(dump.seen)
    body = lines[lines.index(f" {START_MARK}#") :].split("\n", 1)[1]
    body = body[: body.index(f" {END_MARK}#")].rsplit("\n", 1)[0] + "\n"
    body = "".join(line + "\n" for line in body.splitlines() if f" {START_MARK}#" not in line)
    recorded_path = tmp_path / "candump.log"
    recorded_path.write_text(body)
    recorded: list[Frame] = list(read_frames([recorded_path]))
    assert [(f.arbitration_id, f.data) for f in recorded] == [
        (f.arbitration_id, f.data) for f in frames
    ]
    # 2 s of log at speed 2: 1 s on the bus; 10 %: the guest's slow syscalls and scheduling.
    span_s = (recorded[-1].t_ns - recorded[0].t_ns) / 1e9
    assert span_s == pytest.approx(1.0, rel=0.1)
    assert "sent 143 frames (0 send errors)" in done.stdout
