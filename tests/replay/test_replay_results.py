"""Replay results as the tools read them (units, value tables, absolute start), and replay onto
a bus with can.player's options."""

from __future__ import annotations

import json
import threading
from datetime import datetime, timezone

import can
import numpy as np
import pytest
from replay_traffic import drive_table

from vtms_ecu.cli.main import main
from vtms_ecu.recordings import Frame, table_frames, write_log
from vtms_ecu.replay import PlayOptions, play, replay
from vtms_ecu.replay.results import META_KEY, results_meta, sidecar, write_results
from vtms_ecu.service.clock import FakeClock
from vtms_ecu.service.core import ServiceCore

S = 1_000_000_000
#: 2023-11-14 22:13:20 UTC: the log's clock is absolute, as candump's is.
START_NS = 1_700_000_000 * S


@pytest.fixture(scope="module")
def result(db, vehicle, tmp_path_factory):
    frames = table_frames(drive_table(20.0), db, start_ns=START_NS)
    path = tmp_path_factory.mktemp("results") / "drive.log"
    write_log(path, frames)
    return replay([path], ServiceCore(db, vehicle))


def test_meta_units_value_tables_and_start(result, db) -> None:
    meta = results_meta(result, db)
    assert meta.start_ns == result.start_ns == START_NS
    assert meta.start_utc == datetime(2023, 11, 14, 22, 13, 20, tzinfo=timezone.utc)
    assert meta.units["time_s"] == "s"
    assert meta.units["ValveBridgeTemp"] == "degC"
    assert meta.units["EngineSpeed"] == "rpm" and meta.units["BMEP"] == "bar"
    assert meta.value_tables["ServiceMode"] == {
        0: "Init",
        1: "Normal",
        2: "Degraded",
        3: "Fallback",
    }
    assert meta.value_tables["ValveBridgeTempQual"][2] == "Substitute"
    assert "FaultFlags" not in meta.value_tables  # a list of bits, not values: in the comment


def test_a_relative_time_base_has_no_absolute_start(db, vehicle, tmp_path) -> None:
    path = tmp_path / "relative.log"
    write_log(path, table_frames(drive_table(5.0), db))  # times from 0: no wall clock
    meta = results_meta(replay([path], ServiceCore(db, vehicle)), db)
    assert meta.start_ns is None and meta.as_json()["start_utc"] is None


def test_parquet_carries_units_and_start_in_its_metadata(result, db, tmp_path) -> None:
    pq = pytest.importorskip("pyarrow.parquet")
    path = write_results(result, tmp_path / "r.parquet", db)
    schema = pq.read_schema(path)
    assert schema.field("ValveBridgeTemp").metadata[b"unit"] == b"degC"
    assert schema.field("time_s").metadata[b"unit"] == b"s"
    meta = json.loads(schema.metadata[META_KEY.encode()])
    assert meta["start_utc"] == "2023-11-14T22:13:20.000000+00:00"
    assert meta["units"]["AmbientTemp"] == "degC"
    assert meta["value_tables"]["ServiceMode"]["1"] == "Normal"
    import pandas as pd

    assert pd.read_parquet(path).equals(result.table)  # the table itself unchanged


def test_csv_has_its_units_beside_it(result, db, tmp_path) -> None:
    import pandas as pd

    path = write_results(result, tmp_path / "r.csv", db)
    assert list(pd.read_csv(path).columns) == list(result.table.columns)
    meta = json.loads(sidecar(path).read_text())
    assert sidecar(path).name == "r.csv.meta.json"
    assert meta["units"]["VehicleSpeed"] == "km/h"
    assert meta["start_ns"] == START_NS


def test_mf4_opens_in_asammdf_with_units_value_tables_and_start(result, db, tmp_path) -> None:
    asammdf = pytest.importorskip("asammdf")
    path = write_results(result, tmp_path / "r.mf4", db)
    mdf = asammdf.MDF(path)
    try:
        assert mdf.header.start_time == datetime(2023, 11, 14, 22, 13, 20, tzinfo=timezone.utc)
        temp = mdf.get("ValveBridgeTemp")
        assert temp.unit == "degC"
        assert np.allclose(temp.samples, result.table["ValveBridgeTemp"])
        assert np.allclose(temp.timestamps, result.table["time_s"])
        mode = mdf.get("ServiceMode")  # physical values: the DBC's names
        assert set(mode.samples.tolist()) <= {b"Init", b"Normal", b"Degraded", b"Fallback"}
        assert mode.samples[-1] == b"Normal"
        raw = mdf.get("ServiceMode", raw=True)
        assert raw.samples[-1] == 1
    finally:
        mdf.close()


def test_cli_writes_each_format_and_refuses_others(result, db, tmp_path, capsys) -> None:
    log = tmp_path / "drive.log"
    write_log(log, table_frames(drive_table(3.0), db, start_ns=START_NS))
    for suffix in (".csv", ".mf4", ".parquet"):
        assert main(["replay", str(log), "--out", str(tmp_path / f"r{suffix}")]) == 0
    assert main(["replay", str(log), "--out", str(tmp_path / "r.xlsx")]) == 2
    assert "results are written as .parquet, .csv, .mf4" in capsys.readouterr().err


# --- onto a bus, as can.player --------------------------------------------------------------


def frames_at(*times_s: float) -> list[Frame]:
    return [Frame(round(t * S), 0x100, bytes(8)) for t in times_s]


def schedule(frames, options) -> list[int]:
    clock = FakeClock()
    sent: list[int] = []
    play(frames, lambda f: sent.append(clock.now_ns()), clock, options=options)
    return sent


def test_skip_shortens_long_pauses_only() -> None:
    sent = schedule(frames_at(0, 1, 11, 12), PlayOptions(skip_s=2.0))
    assert sent == [0, 1 * S, 3 * S, 4 * S]  # the 10 s pause became 2 s, the rest as logged


def test_gap_is_the_least_time_between_frames() -> None:
    sent = schedule(frames_at(0, 0.001, 0.002, 1.0), PlayOptions(gap_s=0.01))
    assert sent == [0, 10_000_000, 20_000_000, 1 * S + 20_000_000 - 2_000_000]


def test_ignore_timestamps_sends_frame_after_frame() -> None:
    sent = schedule(frames_at(0, 5, 50), PlayOptions(ignore_timestamps=True, gap_s=0.5))
    assert sent == [0, S // 2, S]


def test_a_new_pass_follows_the_last_frame() -> None:
    frames = frames_at(0, 1, 2)
    stats_clock = FakeClock()
    sent: list[int] = []
    stats = play(
        frames + frames,
        lambda f: sent.append(stats_clock.now_ns()),
        stats_clock,
        options=PlayOptions(speed=2.0, gap_s=0.25),
    )
    assert sent == [0, S // 2, S, S + S // 4, S + 3 * S // 4, 2 * S + S // 4]
    assert stats.passes == 2 and stats.drift == 0.0


def test_cli_to_bus_loops_and_selects_log_channels(db, tmp_path) -> None:
    log = tmp_path / "two_channels.log"
    log.write_text(
        "(1700000000.000000) can0 100#0011223344556677\n"
        "(1700000000.001000) can1 110#0011223344556677\n"
        "(1700000000.002000) can0 120#0011223344556677\n"
    )
    channel = "vtms-player-test"
    received: list[int] = []
    with can.Bus(interface="virtual", channel=channel) as listener:
        done = threading.Event()

        def listen() -> None:
            while not done.is_set():
                msg = listener.recv(0.05)
                if msg is not None:
                    received.append(msg.arbitration_id)

        thread = threading.Thread(target=listen)
        thread.start()
        argv = ["replay", str(log), "--to-bus", "-i", "virtual", "-c", channel]
        try:
            assert main([*argv, "--loop", "3", "--log-channel", "can0", "--gap", "0.001"]) == 0
        finally:
            done.set()
            thread.join()
    assert received == [0x100, 0x120] * 3
