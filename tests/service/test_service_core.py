"""The deterministic service core: frames and times in, output frames out."""

from __future__ import annotations

import math

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from service_frames import MS, InputFrames

from vtms_ecu.canio.dbc import OUTPUT_MESSAGES, SIGMA_SIGNALS, e2e_data_id
from vtms_ecu.canio.e2e import E2EChecker, E2EProtector, E2EStatus
from vtms_ecu.canio.faults import FaultFlag, Qualifier, ServiceMode
from vtms_ecu.model.network import State
from vtms_ecu.service.core import CoreSnapshot, ServiceCore, drive_frames

S = 1000 * MS
RPM = 2 * math.pi / 60


def decode(db, frames: list[can.Message]) -> dict[str, dict[str, object]]:
    return {
        db.get_message_by_frame_id(f.arbitration_id).name: db.decode_message(
            f.arbitration_id, f.data, decode_choices=False
        )
        for f in frames
    }


def run_nominal(core: ServiceCore, inputs: InputFrames, t1_ns: int, t0_ns: int = 0):
    return list(drive_frames(core, inputs.nominal(t0_ns, t1_ns), start_ns=t0_ns))


def test_first_tick_publishes_every_frame_not_available(core, db) -> None:
    frames = core.tick(0)
    out = decode(db, frames)
    assert set(out) == set(OUTPUT_MESSAGES)
    status = out["VirtualTempStatus"]
    assert status["ServiceMode"] == ServiceMode.INIT
    for q in (
        "StagnantCoolantTempQual",
        "ValveBridgeTempQual",
        "CoolantTempEngineOutModelQual",
        "OilTempModelQual",
    ):
        assert status[q] == Qualifier.NOT_AVAILABLE
    # No model, no sigma: every sigma is the raw NotAvailable value.
    sigma = db.get_message_by_name("VirtualTempSigma")
    raw = next(f for f in frames if f.arbitration_id == sigma.frame_id)
    named = sigma.decode(raw.data)
    assert {str(named[s]) for s in SIGMA_SIGNALS.values()} == {"NotAvailable"}
    assert all(math.isnan(x) for x in core.status().sigmas_K)
    assert not core.status().model_running


def test_inputs_decoded_to_si_and_mode_normal(core, inputs, db) -> None:
    ticks = run_nominal(core, inputs, 1 * S)
    status = core.status()
    assert status.mode is ServiceMode.NORMAL
    assert status.model_running
    assert status.faults == FaultFlag(0)
    si = status.inputs
    # Tolerances: half a raw bit of each DBC scaling.
    assert si["engine_speed_rad_s"] == pytest.approx(2000 * RPM, abs=0.125 * RPM)
    assert si["bmep_Pa"] == pytest.approx(8.0e5, abs=0.005e5)
    assert si["vehicle_speed_m_s"] == pytest.approx(50 / 3.6, abs=0.005 / 3.6)
    assert si["temp_ambient_K"] == pytest.approx(293.15, abs=0.05)
    assert si["engine_running"] is True
    assert si["coolant_pump_duty"] is None  # raw 255: the mechanical pump
    assert si["fan_duty"] == 0.0
    last = decode(db, ticks[-1][1])
    assert last["VirtualTempStatus"]["ServiceMode"] == ServiceMode.NORMAL
    assert last["VirtualTempStatus"]["ValveBridgeTempQual"] == Qualifier.VALID
    # Started cold from the measured 20 degC coolant, one second ago: still close to it.
    temps = last["VirtualTemps"]
    assert 19.0 < temps["CoolantTempEngineOutModel"] < 25.0
    assert temps["ValveBridgeTemp"] > temps["StagnantCoolantTemp"]


def _good_then(core, inputs, make_bad) -> can.Message:
    """Feed a good EngineData (2000 rpm) then the frame ``make_bad`` builds (4000 rpm)."""
    core.tick(0)
    core.on_frame(inputs.frame("EngineData"), 1 * MS)
    bad = make_bad(inputs)
    core.on_frame(bad, 21 * MS)
    core.tick(100 * MS)
    return bad


def _bad_crc(inputs: InputFrames) -> can.Message:
    msg = inputs.frame("EngineData", EngineSpeed=4000.0)
    data = bytearray(msg.data)
    data[0] ^= 0x5A
    msg.data = data
    return msg


def _repeated(inputs: InputFrames) -> can.Message:
    # A second sender starts at counter 0 again: the counter of the frame before.
    other = InputFrames(inputs.db)
    return other.frame("EngineData", EngineSpeed=4000.0)


def _skipped(inputs: InputFrames) -> can.Message:
    # Counter 0 was accepted; counter 3 skips two frames (only one lost frame is tolerated).
    for _ in range(2):
        inputs.frame("EngineData")
    return inputs.frame("EngineData", EngineSpeed=4000.0)


def _wrong_length(inputs: InputFrames) -> can.Message:
    msg = inputs.frame("EngineData", EngineSpeed=4000.0)
    msg.data = msg.data[:7]
    msg.dlc = 7
    return msg


@pytest.mark.parametrize(
    ("make_bad", "status"),
    [
        (_bad_crc, E2EStatus.WRONG_CRC),
        (_repeated, E2EStatus.REPEATED),
        (_skipped, E2EStatus.WRONG_SEQUENCE),
        (_wrong_length, E2EStatus.WRONG_LENGTH),
    ],
    ids=["bad_crc", "repeated_counter", "skipped_counters", "wrong_length"],
)
def test_e2e_rejected_frames_are_not_used_and_counted(core, inputs, make_bad, status) -> None:
    _good_then(core, inputs, make_bad)
    counters = core.counters()
    assert counters[f"rx.EngineData.{status.value}"] == 1
    assert counters["rx.rejected"] == 1
    assert counters["rx.used"] == 1
    assert core.status().inputs["engine_speed_rad_s"] == pytest.approx(2000 * RPM, abs=0.2)


def test_one_lost_frame_is_tolerated_and_used(core, inputs) -> None:
    def one_lost(i: InputFrames) -> can.Message:
        i.frame("EngineData")  # counter 1 never arrives
        # A plausible change over 40 ms (the supervision rejects faster ones as implausible).
        return i.frame("EngineData", EngineSpeed=2400.0)

    _good_then(core, inputs, one_lost)
    assert core.counters()["rx.EngineData.ok_some_lost"] == 1
    assert core.status().inputs["engine_speed_rad_s"] == pytest.approx(2400 * RPM, abs=0.2)


def test_e2e_fault_flag_after_repeated_rejections(core, inputs, db) -> None:
    run_nominal(core, inputs, 1 * S)
    t = 1 * S
    for k in range(6):  # the debounce sets the bit at 5 rejections in a row
        core.on_frame(_bad_crc(inputs), t + k * 20 * MS)
    out = decode(db, core.tick(t + 200 * MS))
    assert out["VirtualTempStatus"]["FaultFlags"] & FaultFlag.ENGINE_DATA_E2E


def test_out_of_range_signal_not_used_and_flagged(core, inputs, db) -> None:
    run_nominal(core, inputs, 1 * S)
    message = db.get_message_by_name("EngineData")
    raw = bytearray(
        message.encode({"EngineData_CRC": 0, "EngineData_Counter": 0, "EngineRunning": 1,
                        "EngineSpeed": 16300.0, "BMEP": 8.0}, strict=False)
    )  # fmt: skip
    # A well-protected frame whose speed is beyond the DBC's 16000 rpm.
    protector = E2EProtector(e2e_data_id(message), 8)
    checker = core._decoder.checker("EngineData")  # continue the sender's counter
    for _ in range((checker.last_counter + 1) % 15):
        protector.protect(bytearray(8))
    protector.protect(raw)
    frame = can.Message(arbitration_id=message.frame_id, is_extended_id=False, data=raw)
    assert core.on_frame(frame, 1 * S)
    out = decode(db, core.tick(1 * S + 100 * MS))
    assert core.counters()["rx.EngineData.implausible"] == 1
    assert out["VirtualTempStatus"]["FaultFlags"] & FaultFlag.ENGINE_SPEED_IMPLAUSIBLE
    assert core.status().inputs["engine_speed_rad_s"] < 16000 * RPM


def test_outputs_at_their_cycle_with_consecutive_e2e_counters(db, vehicle, inputs) -> None:
    core = ServiceCore(db, vehicle, dt_s=0.05)  # two ticks per 100 ms output cycle
    ticks = run_nominal(core, inputs, 2 * S)
    sent = [(t, f) for t, frames in ticks for f in frames]
    for name in OUTPUT_MESSAGES:
        message = db.get_message_by_name(name)
        times = [t for t, f in sent if f.arbitration_id == message.frame_id]
        assert np.all(np.diff(times) == 100 * MS)
        checker = E2EChecker(e2e_data_id(message), 8)
        statuses = {checker.check(f.data) for _, f in sent if f.arbitration_id == message.frame_id}
        assert statuses == {E2EStatus.INITIAL, E2EStatus.OK}
    # Ticks at 0, 50, ..., 2000 ms; the model starts at the first (every input came at 0).
    assert core.counters()["model.steps"] == 40


def test_input_ages_at_the_latest_tick(core, inputs) -> None:
    run_nominal(core, inputs, 1 * S)  # the last tick at 1 s, inputs until 0.98 / 0.9 s
    frames = inputs.nominal(1 * S, 1500 * MS, skip=("CoolantData",))
    list(drive_frames(core, frames, start_ns=1 * S))  # ticks until 1.5 s
    ages = core.status().input_age_ns
    assert ages["EngineData"] == 20 * MS  # the last one at 1.48 s
    assert ages["VehicleData"] == 100 * MS  # at 1.4 s
    assert ages["CoolantData"] == 600 * MS  # at 0.9 s, none since


def test_engine_data_timeout_falls_back_to_substitute(core, inputs, db) -> None:
    run_nominal(core, inputs, 1 * S)
    frames = inputs.nominal(1 * S, 2 * S, skip=("EngineData",))
    ticks = list(drive_frames(core, frames, start_ns=1 * S))
    out = decode(db, ticks[-1][1])["VirtualTempStatus"]
    assert out["FaultFlags"] & FaultFlag.ENGINE_DATA_TIMEOUT
    assert out["ServiceMode"] == ServiceMode.FALLBACK
    assert out["ValveBridgeTempQual"] == Qualifier.SUBSTITUTE
    status = core.status()
    assert "engine_speed_rad_s" in status.substituted
    assert status.inputs["engine_speed_rad_s"] == core.vehicle.engine.rated_speed_rad_s


def test_loop_lag_and_overrun_published(core, inputs, db) -> None:
    run_nominal(core, inputs, 1 * S)
    out = decode(db, core.tick(1 * S + 100 * MS, lag_ns=12_345_678, deadline_missed=True))
    status = out["VirtualTempStatus"]
    assert status["LoopLag"] == pytest.approx(12.3, abs=0.05)  # 0.1 ms per bit
    assert status["FaultFlags"] & FaultFlag.LOOP_OVERRUN
    assert core.counters()["tick.deadline_missed"] == 1


def test_same_frames_same_outputs_bit_for_bit(db, vehicle, inputs) -> None:
    streams = []
    for _ in range(2):
        core = ServiceCore(db, vehicle)
        frames = InputFrames(db).nominal(0, 30 * S)
        streams.append(
            [
                (t, f.arbitration_id, bytes(f.data))
                for t, fs in drive_frames(core, frames)
                for f in fs
            ]
        )
    assert streams[0] == streams[1]
    assert len(streams[0]) == len(OUTPUT_MESSAGES) * 301


def test_restore_before_start_replaces_the_cold_start(core, inputs) -> None:
    warm = State.uniform(353.15)
    core.restore(CoreSnapshot(0, "x", "y", warm))
    core.tick(0)
    assert core.model_state is None  # still INIT: nothing to start from yet
    run_nominal(core, inputs, 1 * S, t0_ns=0)
    temps = core.status().temps_K
    assert temps["temp_coolant_engine_out_model_K"] > 340.0  # warm, not the 20 degC sensor
    snap = core.snapshot()
    assert snap.vehicle_digest == core.vehicle.digest
    assert snap.model_state is core.model_state


def test_insane_model_state_is_reinitialised_and_flagged(core, inputs, db) -> None:
    run_nominal(core, inputs, 1 * S)
    core.restore(State.uniform(5000.0))  # finite, far beyond any engine
    frames = inputs.nominal(1 * S, 1 * S + 200 * MS)
    ticks = list(drive_frames(core, frames, start_ns=1 * S))
    out = decode(db, ticks[-1][1])
    assert core.counters()["model.reinit"] == 1
    assert out["VirtualTempStatus"]["FaultFlags"] & FaultFlag.MODEL_STATE_INVALID
    assert out["VirtualTempStatus"]["ServiceMode"] == ServiceMode.FALLBACK
    # Re-initialised from the measured 20 degC coolant; in fallback the valve bridge errs hot
    # (full-load metal above the coolant plus the fallback margin), never the 5000 K.
    temps = out["VirtualTemps"]
    assert temps["CoolantTempEngineOutModel"] < 30.0
    assert temps["CoolantTempEngineOutModel"] + 50.0 < temps["ValveBridgeTemp"] < 400.0


def test_restore_refuses_a_broken_state(core) -> None:
    with pytest.raises(ValueError, match="finite"):
        core.restore(State.uniform(float("nan")))


def test_ticks_never_go_back(core) -> None:
    core.tick(10 * MS)
    with pytest.raises(ValueError, match="before the previous tick"):
        core.tick(5 * MS)


def test_other_frames_counted_and_ignored(core, db) -> None:
    core.tick(0)
    assert not core.on_frame(can.Message(arbitration_id=0x555, data=b"\x01\x02"), MS)
    assert not core.on_frame(can.Message(arbitration_id=0x100, is_extended_id=True), MS)
    assert not core.on_frame(can.Message(is_error_frame=True), MS)
    counters = core.counters()
    assert counters["rx.not_input"] == 2
    assert counters["rx.error_frame"] == 1
    assert counters["rx.used"] == 0


@settings(max_examples=100, deadline=None)
@given(frame_id=st.sampled_from([0x100, 0x110, 0x120, 0x7FF]), data=st.binary(max_size=8))
def test_any_payload_never_raises(db, vehicle, frame_id: int, data: bytes) -> None:
    core = ServiceCore(db, vehicle)
    core.tick(0)
    core.on_data(frame_id, data, MS)
    assert len(core.tick(100 * MS)) == len(OUTPUT_MESSAGES)
