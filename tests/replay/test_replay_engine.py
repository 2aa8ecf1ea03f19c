"""Replay through the service core: determinism, live == replay, results, causes, CLI."""

from __future__ import annotations

import itertools
import math
import threading

import can
import numpy as np
import pandas as pd
import pytest
from replay_traffic import drive_table, noise_frames

from vtms_ecu.canio.dbc import OUTPUT_MESSAGES, SIGMA_SIGNALS, not_available_value
from vtms_ecu.cli.main import main
from vtms_ecu.errors import DataError, StateFileError
from vtms_ecu.model.network import State
from vtms_ecu.persistence.fileformat import StoredState, encode
from vtms_ecu.recordings import Frame, read_recording, table_frames, write_log
from vtms_ecu.replay import RESULT_INPUTS, RESULT_OUTPUTS, replay, replay_frames
from vtms_ecu.replay.report import summary_lines
from vtms_ecu.replay.state import restore_from_file
from vtms_ecu.service.clock import FakeClock
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.service.daemon import BusLink, Daemon

S = 1_000_000_000
_channels = itertools.count()


@pytest.fixture(scope="module")
def drive_log(tmp_path_factory, traffic):
    path = tmp_path_factory.mktemp("replay") / "drive.blf"
    write_log(path, traffic)
    return path


def test_results_have_a_row_per_publish_tick(drive_log, db, vehicle):
    result = replay([drive_log], ServiceCore(db, vehicle))
    t = result.table
    assert list(t.columns) == ["time_s", *RESULT_OUTPUTS, *RESULT_INPUTS]
    # 30 s of log on the 100 ms grid from the first frame: ticks at 0 .. 30.0 s, one more after.
    assert len(t) == result.ticks == 302
    assert np.allclose(np.diff(t["time_s"]), 0.1)
    assert (t["ServiceMode"].iloc[-100:] == 1).all()  # Normal once the inputs are in
    assert t["FaultFlags"].iloc[-1] == 0
    # The inputs as received, in DBC units (the last row: the table's last second).
    last = drive_table(30.0).iloc[-1]
    assert t["CoolantTempEngineOut"].iloc[-1] == pytest.approx(
        last["coolant_engine_out_degC"], abs=0.1
    )  # 0.1 degC: the DBC resolution
    assert t["EngineSpeed"].iloc[-1] == pytest.approx(last["engine_speed_rpm"], abs=0.25)
    # Unrelated traffic never reached the core: the reader filtered it.
    assert result.counters["rx.not_input"] == 0
    assert result.counters["rx.used"] == 1501 + 301 + 301


def test_results_carry_each_sigma_and_every_qualifier_by_dbc_name(drive_log, db, vehicle):
    t = replay([drive_log], ServiceCore(db, vehicle)).table
    for temp, sigma in SIGMA_SIGNALS.items():
        values = t[sigma].to_numpy()
        assert np.isnan(values[0]), sigma  # the first tick: INIT, no model, NotAvailable
        running = t["ServiceMode"].to_numpy() != 0
        assert np.all(np.isfinite(values[running])) and np.all(values[running] > 0), sigma
        assert t[f"{temp}Qual"].dtype == np.int64
    # Valid only within its limit, as the vehicle file says.
    limits = vehicle.uncertainty.limits_K
    for temp, name in (("ValveBridgeTemp", "valve_bridge"), ("OilTempModel", "oil")):
        valid = t[f"{temp}Qual"] == 0
        assert (t.loc[valid, f"{temp}Sigma"] <= limits[name]).all()


def test_same_log_twice_is_bit_identical_and_formats_agree(
    drive_log, traffic, db, vehicle, tmp_path
):
    a = replay([drive_log], ServiceCore(db, vehicle)).table
    b = replay([drive_log], ServiceCore(db, vehicle)).table
    assert a.equals(b)
    assert a.to_numpy().tobytes() == b.to_numpy().tobytes()
    log = tmp_path / "drive.log"
    write_log(log, traffic)
    assert replay([log], ServiceCore(db, vehicle)).table.equals(a)
    # In memory, without a file: the same rows.
    assert replay_frames(traffic, ServiceCore(db, vehicle)).table.equals(a)


def _live_run(db, vehicle, frames: list[Frame], until_ns: int):
    """The daemon on a virtual bus with a fake clock; a recorder sees every frame on the bus."""
    channel = f"vtms-replay-live-{next(_channels)}"
    clock = FakeClock()
    core = ServiceCore(db, vehicle)

    def factory():
        return can.Bus(
            interface="virtual",
            channel=channel,
            can_filters=core.can_filters(),
            preserve_timestamps=True,  # frames keep the fake clock's time stamps
        )

    link = BusLink(factory, clock, name="live")
    link.open()
    sender = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    recorder = can.Bus(interface="virtual", channel=channel)
    for f in frames:
        msg = can.Message(
            timestamp=f.t_ns / S,
            arbitration_id=f.arbitration_id,
            is_extended_id=f.is_extended,
            data=f.data,
        )
        clock.call_at(f.t_ns, lambda m=msg: sender.send(m))
    Daemon(core, link, clock).run(threading.Event(), until_ns=until_ns)
    recorded = []
    while (msg := recorder.recv(0.0)) is not None:
        recorded.append(
            Frame(
                round(msg.timestamp * 1e6) * 1000,
                msg.arbitration_id,
                bytes(msg.data),
                msg.is_extended_id,
            )
        )
    sender.shutdown()
    recorder.shutdown()
    link.close()
    return recorded, core.counters()


def test_live_run_and_the_replay_of_its_recording_agree(db, vehicle, tmp_path):
    inputs = table_frames(drive_table(20.0), db)
    frames = sorted(inputs + noise_frames(20.0, 100.0), key=lambda f: f.t_ns)
    recorded, counters = _live_run(db, vehicle, frames, until_ns=20 * S)
    assert counters["rx.used"] == 1000 + 200 + 200  # the daemon saw the inputs, not the noise
    assert counters["rx.not_input"] == 0
    log = tmp_path / "live.blf"
    write_log(log, recorded)
    out_ids = {db.get_message_by_name(n).frame_id for n in OUTPUT_MESSAGES}
    live = [f for f in recorded if f.arbitration_id in out_ids]
    assert len(live) == len(OUTPUT_MESSAGES) * 200  # 20 s of every output at 100 ms
    result = replay([log], ServiceCore(db, vehicle))
    replayed = []
    for name in OUTPUT_MESSAGES:
        message = db.get_message_by_name(name)
        live_rows = [
            message.decode(f.data, decode_choices=False)
            for f in live
            if f.arbitration_id == message.frame_id
        ]
        for signal in live_rows[0]:
            if signal in result.table.columns:
                replayed = result.table[signal].to_numpy()[: len(live_rows)]
                live_values = [row[signal] for row in live_rows]
                if signal in SIGMA_SIGNALS.values():  # the results say NaN for NotAvailable
                    na = not_available_value(message.get_signal_by_name(signal))
                    live_values = [math.nan if v == na else v for v in live_values]
                np.testing.assert_array_equal(replayed, live_values, err_msg=signal)
    assert len(replayed) == 200


def test_rejected_frames_are_counted_by_cause(traffic, db, vehicle, tmp_path):
    bad = list(traffic)
    coolant_id = db.get_message_by_name("CoolantData").frame_id
    hits = [i for i, f in enumerate(bad) if f.arbitration_id == coolant_id][100:110]
    for i in hits:
        data = bytearray(bad[i].data)
        data[0] ^= 0x5A  # wrong CRC
        bad[i] = bad[i]._replace(data=bytes(data))
    log = tmp_path / "bad.log"
    write_log(log, bad)
    result = replay([log], ServiceCore(db, vehicle))
    assert result.counters["rx.CoolantData.wrong_crc"] == 10
    assert result.counters["rx.rejected"] == 10
    text = "\n".join(summary_lines(result))
    assert "CoolantData.wrong_crc 10" in text


def test_input_frames_before_the_first_output_are_not_fed(db, vehicle, tmp_path):
    frames = table_frames(drive_table(10.0), db)
    status_id = db.get_message_by_name("VirtualTempStatus").frame_id
    # The service's own first output at 5 s: it started then; earlier inputs were not seen.
    frames.append(Frame(5 * S, status_id, bytes(8)))
    log = tmp_path / "late.log"
    write_log(log, sorted(frames, key=lambda f: f.t_ns))
    result = replay([log], ServiceCore(db, vehicle))
    assert result.before_origin == 250 + 50 + 50
    assert result.duration_s == pytest.approx(5.1)  # 5 .. 10 s and the tick after the end


def test_no_input_frames_is_a_data_error(db, vehicle, tmp_path):
    log = tmp_path / "noise.log"
    write_log(log, noise_frames(2.0, 50.0))
    with pytest.raises(DataError, match="no input frames"):
        replay([log], ServiceCore(db, vehicle))


def test_state_file_starts_the_model_warm(drive_log, db, vehicle, tmp_path):
    path = tmp_path / "state.json"
    saved_ns = 1_760_000_000 * S  # any wall time: replay does not date the file
    stored = StoredState(State.uniform(363.15), vehicle.id, vehicle.digest, saved_ns, 1, 288.15)
    path.write_bytes(encode(stored))
    core = ServiceCore(db, vehicle)
    restore_from_file(core, path)
    warm = replay([drive_log], core).table
    cold = replay([drive_log], ServiceCore(db, vehicle)).table
    running = warm["ServiceMode"] == 1
    assert warm.loc[running, "OilTempModel"].iloc[0] > 85  # from 90 degC, not from 15
    assert cold.loc[running, "OilTempModel"].iloc[0] < 20
    (tmp_path / "other.json").write_bytes(b"{}")
    with pytest.raises(StateFileError):
        restore_from_file(ServiceCore(db, vehicle), tmp_path / "other.json")


def test_cli_replay_writes_results_plot_and_summary(drive_log, tmp_path, capsys):
    out, png = tmp_path / "r.parquet", tmp_path / "r.png"
    assert main(["replay", str(drive_log), "--out", str(out), "--plot", str(png)]) == 0
    printed = capsys.readouterr().out
    assert "frames used 2103, rejected 0" in printed and "faults seen" in printed
    table = pd.read_parquet(out)
    assert len(table) == 302 and png.stat().st_size > 10_000
    csv = tmp_path / "r.csv"
    assert main(["replay", str(drive_log), "--out", str(csv)]) == 0
    assert pd.read_csv(csv)["ServiceMode"].iloc[-1] == 1
    assert main(["replay", str(drive_log), "--out", str(tmp_path / "r.xlsx")]) == 2
    assert capsys.readouterr().err.startswith("error: ")


@pytest.mark.data
@pytest.mark.slow
@pytest.mark.parametrize(
    ("preset", "name"),
    [
        ("carobd", "carobd/live5.csv"),
        ("kit-seat-leon", "kit_seat_leon/2017-07-11_Seat_Leon_KA_KA_Stau.csv"),
    ],
)
def test_real_recordings_imported_and_replayed(shared_data, db, vehicle, tmp_path, preset, name):
    # CI time: the first 5 minutes of one file per preset; the benchmark replays all of them.
    df = read_recording(shared_data / name, preset, vehicle)
    df = df[df["time_s"] <= 300.0]
    log = tmp_path / "real.blf"
    write_log(log, table_frames(df, db))
    result = replay([log], ServiceCore(db, vehicle))
    t = result.table
    assert result.counters["rx.rejected"] == 0
    assert (t["ServiceMode"].iloc[50:] == 1).all()
    # The model warms up from the measured start temperature: it starts where the sensor is.
    start = t.loc[t["ServiceMode"] == 1].iloc[0]
    assert start["CoolantTempEngineOutModel"] == pytest.approx(
        start["CoolantTempEngineOut"], abs=1.0
    )  # 1 K: the OBD sensor's resolution
    assert t["CoolantTempEngineOutModel"].iloc[-1] > start["CoolantTempEngineOutModel"] + 5
