"""CAN FD frames on the input IDs are not classic frames: counted and rejected (issue 23, 4)."""

from __future__ import annotations

from pathlib import Path

import can
from service_frames import MS, InputFrames

from vtms_ecu.recordings import ReadStats
from vtms_ecu.replay import replay
from vtms_ecu.service.core import ServiceCore

BAD = Path(__file__).resolve().parents[1] / "data" / "bad_input"


def test_an_fd_frame_of_8_bytes_on_an_input_id_is_rejected(db, vehicle) -> None:
    feed = InputFrames(db)
    classic = feed.frame("EngineData", EngineSpeed=3000.0)
    fd = can.Message(
        arbitration_id=classic.arbitration_id, data=classic.data, is_fd=True, is_extended_id=False
    )
    assert len(fd.data) == 8  # same length and payload as a valid classic frame
    core = ServiceCore(db, vehicle)
    assert core.on_frame(fd, 0) is False  # was: used as a classic frame
    assert core.on_frame(classic, 20 * MS) is True
    c = core.counters()
    assert c["rx.fd_frame"] == 1 and c["rx.rejected"] == 1 and c["rx.used"] == 1
    assert core.on_data(classic.arbitration_id, classic.data, 40 * MS, is_fd=True) is False
    assert core.counters()["rx.fd_frame"] == 2


def test_replay_rejects_the_fd_line_of_a_candump_log(db, vehicle) -> None:
    result = replay([BAD / "candump_fd_8_bytes.log"], ServiceCore(db, vehicle), stats=ReadStats())
    assert result.counters["rx.fd_frame"] == 1
    assert result.counters["rx.total"] == 20
