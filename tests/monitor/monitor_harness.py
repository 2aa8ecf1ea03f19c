"""Runs in a terminal for the tmux tests (tests/monitor/test_monitor_tmux.py).

The real daemon (the demo's vehicle and daemon, in real time) publishes on a python-can virtual
channel; ``vtms-ecu monitor`` runs on the same channel in this process, through ``main`` as the
command would. Meanwhile: a warning is logged, five VirtualTemps frames with a wrong CRC are
sent, and text is written straight to file descriptor 2 (stderr, the terminal unless the test
redirects it), as a library printing behind the logger's back would.

    python monitor_harness.py DURATION_S
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time

import can

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.cli.main import main
from vtms_ecu.service.demo import run_demo
from vtms_ecu.vehicle import load_vehicle

CHANNEL = "vtms-monitor-harness"
#: Payload of the corrupted frames; its CRC byte does not match (the test checks the count).
BAD_PAYLOAD = bytes([0x00, 0x05, 1, 2, 3, 4, 5, 6])


def _disturb(frame_id: int) -> None:
    time.sleep(1.0)
    logging.getLogger("harness").warning("harness_warning while the view runs")
    with can.Bus(interface="virtual", channel=CHANNEL) as bus:
        for _ in range(5):
            bus.send(can.Message(arbitration_id=frame_id, data=BAD_PAYLOAD, is_extended_id=False))
    time.sleep(0.5)
    os.write(2, b"STRAY STRAY STRAY\n" * 3)


def run(duration_s: float) -> int:
    db = load_database()
    stop = threading.Event()
    daemon = threading.Thread(
        target=run_demo,
        args=(db, load_vehicle()),
        kwargs={"speed": 1.0, "duration_s": duration_s + 30, "stop": stop, "channel": CHANNEL},
        daemon=True,
    )
    daemon.start()
    frame_id = db.get_message_by_name("VirtualTemps").frame_id
    threading.Thread(target=_disturb, args=(frame_id,), daemon=True).start()
    try:
        argv = ["monitor", "--interface", "virtual", "--channel", CHANNEL]
        return main([*argv, "--duration", str(duration_s)])
    finally:
        stop.set()
        daemon.join(5.0)


if __name__ == "__main__":
    sys.exit(run(float(sys.argv[1])))
