"""Frames through a python-can virtual bus: SI round trips, rejections, filters, strict encoding."""

from __future__ import annotations

import math

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from vtms_ecu.canio.codec import (
    SI_NAMES,
    Decoded,
    EncodeError,
    InputDecoder,
    make_encoder,
    si_inputs,
    to_dbc,
)
from vtms_ecu.canio.dbc import (
    CONTRACT_SIGNALS,
    COOLANT_PUMP_MECHANICAL,
    INPUT_MESSAGES,
    e2e_data_id,
    not_available_value,
)
from vtms_ecu.canio.e2e import E2EChecker, E2EStatus
from vtms_ecu.canio.faults import FaultFlag, Qualifier, ServiceMode
from vtms_ecu.canio.units import KMH_TO_M_S, RPM_TO_RAD_S, ZERO_DEGC_K
from vtms_ecu.errors import VtmsError

# Off-grid SI values, so that the round trip really rounds.
SI_INPUTS = {
    "engine_speed_rad_s": 2345.67 * RPM_TO_RAD_S,
    "bmep_Pa": -123_456.0,
    "engine_running": True,
    "vehicle_speed_m_s": 87.654 * KMH_TO_M_S,
    "temp_ambient_K": 24.66 + ZERO_DEGC_K,
    "temp_coolant_engine_out_K": 91.234 + ZERO_DEGC_K,
    "coolant_pump_duty": 0.4333,
    "fan_duty": 0.7171,
}
RECV_TIMEOUT_S = 1.0  # the virtual bus delivers on send; this only bounds a broken test


def transfer(tx: can.BusABC, rx: can.BusABC, frame_id: int, data: bytes, t_s: float = 1.0):
    tx.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False, timestamp=t_s))
    message = rx.recv(timeout=RECV_TIMEOUT_S)
    assert message is not None
    return message


def decode_received(decoder: InputDecoder, message: can.Message) -> Decoded | None:
    t_ns = round(message.timestamp * 1e9)
    return decoder.decode(message.arbitration_id, message.data, t_ns, message.is_extended_id)


def si_step(db, signal_name: str) -> float:
    """One DBC resolution step of a signal, in its SI unit."""
    message = next(m for m, signals in CONTRACT_SIGNALS.items() if signal_name in signals)
    scale = db.get_message_by_name(message).get_signal_by_name(signal_name).scale
    (hi,) = si_inputs({signal_name: scale}).values()
    (lo,) = si_inputs({signal_name: 0.0}).values()
    return abs(hi - lo)


def test_every_input_message_round_trips_si_values_over_the_virtual_bus(db, bus_pair):
    tx, rx = bus_pair
    decoder = InputDecoder(db)
    by_message = to_dbc(SI_INPUTS)
    assert set(by_message) == set(INPUT_MESSAGES)
    received: dict[str, object] = {}
    for t, (name, values) in enumerate(by_message.items(), start=1):
        encoder = make_encoder(db, name)
        message = transfer(tx, rx, encoder.frame_id, encoder.encode(values), t_s=float(t))
        decoded = decode_received(decoder, message)
        assert decoded is not None
        assert (decoded.message, decoded.status, decoded.t_ns) == (
            name,
            E2EStatus.INITIAL,
            t * 10**9,
        )
        assert set(decoded.values) == set(CONTRACT_SIGNALS[name])
        received.update(si_inputs(decoded.values))
    assert received["engine_running"] is True
    for name, sent in SI_INPUTS.items():
        if isinstance(sent, bool):
            continue
        signal = next(s for s, si in SI_NAMES.items() if si == name)
        # cantools rounds to the nearest raw value: the error is at most half a step.
        assert received[name] == pytest.approx(sent, abs=0.5 * si_step(db, signal) + 1e-12), name


@pytest.mark.parametrize("name", INPUT_MESSAGES)
@pytest.mark.parametrize("where", ["minimum", "maximum"])
def test_range_limits_round_trip_exactly(db, bus_pair, name, where):
    tx, rx = bus_pair
    encoder = make_encoder(db, name)
    values = {s.name: getattr(s, where) for s in db.get_message_by_name(name).signals}
    values = {k: v for k, v in values.items() if k in CONTRACT_SIGNALS[name]}
    decoded = decode_received(
        InputDecoder(db), transfer(tx, rx, encoder.frame_id, encoder.encode(values))
    )
    assert decoded.values == pytest.approx(values, abs=1e-9)


def test_mechanical_coolant_pump_round_trips_as_none(db, bus_pair):
    tx, rx = bus_pair
    si = {**SI_INPUTS, "coolant_pump_duty": None}
    values = to_dbc(si)["CoolantData"]
    assert values["CoolantPumpDuty"] == COOLANT_PUMP_MECHANICAL
    encoder = make_encoder(db, "CoolantData")
    message = transfer(tx, rx, encoder.frame_id, encoder.encode(values))
    assert message.data[4] == 0xFF
    decoded = decode_received(InputDecoder(db), message)
    assert si_inputs(decoded.values)["coolant_pump_duty"] is None


def test_every_rejection_is_dropped_counted_and_the_next_good_frame_recovers(db, bus_pair):
    tx, rx = bus_pair
    decoder = InputDecoder(db)
    encoder = make_encoder(db, "EngineData")
    good = [
        encoder.encode({"EngineSpeed": 800.0 + i, "BMEP": 1.0, "EngineRunning": 1})
        for i in range(10)
    ]
    corrupted = bytearray(good[1])
    corrupted[3] ^= 0x40
    garbage = bytes.fromhex("deadbeef01234567")
    sequence = [
        (good[0], E2EStatus.INITIAL),
        (bytes(corrupted), E2EStatus.WRONG_CRC),
        (good[1], E2EStatus.OK),
        (good[1], E2EStatus.REPEATED),
        (good[2], E2EStatus.OK),
        (good[4], E2EStatus.OK_SOME_LOST),  # one frame lost: tolerated by default
        (good[7], E2EStatus.WRONG_SEQUENCE),  # two lost: dropped, resynchronised
        (good[8], E2EStatus.OK),
        (good[9][:5], E2EStatus.WRONG_LENGTH),
        (b"", E2EStatus.WRONG_LENGTH),
        (garbage, E2EStatus.WRONG_CRC),
        (good[9], E2EStatus.OK),
    ]
    for data, expected in sequence:
        decoded = decode_received(decoder, transfer(tx, rx, encoder.frame_id, data))
        assert decoded.status is expected, data.hex()
        if expected.usable:
            assert decoded.values["EngineSpeed"] == 800.0 + (data[1] & 0x0F)
        else:
            assert decoded.values == {}
    counts = {status: decoder.counters["EngineData", status] for status in E2EStatus}
    assert counts == {
        E2EStatus.INITIAL: 1,
        E2EStatus.OK: 4,
        E2EStatus.OK_SOME_LOST: 1,
        E2EStatus.REPEATED: 1,
        E2EStatus.WRONG_SEQUENCE: 1,
        E2EStatus.WRONG_CRC: 2,
        E2EStatus.WRONG_LENGTH: 2,
    }
    assert sum(c for (m, _), c in decoder.counters.items() if m != "EngineData") == 0


def test_a_frame_longer_than_8_bytes_is_a_wrong_length(db, bus_pair):
    tx, rx = bus_pair
    encoder = make_encoder(db, "VehicleData")
    data = encoder.encode({"VehicleSpeed": 50.0, "AmbientTemp": 20.0}) + bytes(4)
    tx.send(
        can.Message(arbitration_id=encoder.frame_id, data=data, is_fd=True, is_extended_id=False)
    )
    decoded = decode_received(InputDecoder(db), rx.recv(timeout=RECV_TIMEOUT_S))
    assert decoded.status is E2EStatus.WRONG_LENGTH


def test_reset_after_a_timeout_accepts_the_next_frame_as_initial(db):
    decoder = InputDecoder(db)
    encoder = make_encoder(db, "VehicleData")
    frames = [encoder.encode({"VehicleSpeed": 10.0, "AmbientTemp": 5.0}) for _ in range(8)]
    assert decoder.decode(encoder.frame_id, frames[0], 0).status is E2EStatus.INITIAL
    decoder.reset("VehicleData")  # the service saw the message time out
    assert decoder.decode(encoder.frame_id, frames[6], 1).status is E2EStatus.INITIAL
    assert decoder.decode(encoder.frame_id, frames[7], 2).status is E2EStatus.OK


def test_max_delta_counter_is_configurable(db):
    decoder = InputDecoder(db, max_delta_counter=1)
    encoder = make_encoder(db, "CoolantData")
    values = {"CoolantTempEngineOut": 90.0, "CoolantPumpDuty": 50.0, "FanDuty": 0.0}
    frames = [encoder.encode(values) for _ in range(3)]
    decoder.decode(encoder.frame_id, frames[0], 0)
    assert decoder.decode(encoder.frame_id, frames[2], 1).status is E2EStatus.WRONG_SEQUENCE
    assert decoder.checker("CoolantData").max_delta_counter == 1


def test_a_frame_protected_for_another_message_is_rejected(db):
    # Same payload layout would be accepted without the data ID: masquerading is caught.
    decoder = InputDecoder(db)
    vehicle = make_encoder(db, "VehicleData").encode({"VehicleSpeed": 10.0, "AmbientTemp": 5.0})
    engine_id = make_encoder(db, "EngineData").frame_id
    assert decoder.decode(engine_id, vehicle, 0).status is E2EStatus.WRONG_CRC


def test_other_ids_and_extended_frames_are_not_inputs(db):
    decoder = InputDecoder(db)
    frame = make_encoder(db, "EngineData").encode({"EngineSpeed": 0, "BMEP": 0, "EngineRunning": 0})
    assert decoder.decode(0x7FF, frame, 0) is None
    assert decoder.decode(0x100, frame, 0, is_extended=True) is None
    assert decoder.decode(make_encoder(db, "VirtualTemps").frame_id, frame, 0) is None
    assert sum(decoder.counters.values()) == 0


def test_can_filters_drop_unrelated_ids_on_a_virtual_bus(db):
    decoder = InputDecoder(db)
    assert decoder.receive_ids == (0x100, 0x110, 0x120)
    with (
        can.Bus(interface="virtual", channel="vtms-canio-filters") as tx,
        can.Bus(
            interface="virtual", channel="vtms-canio-filters", can_filters=decoder.can_filters()
        ) as rx,
    ):
        unrelated = [(0x101, False), (0x300, False), (0x7FF, False), (0x100, True), (0x120, True)]
        for frame_id, extended in unrelated:
            tx.send(can.Message(arbitration_id=frame_id, data=bytes(8), is_extended_id=extended))
        for frame_id in decoder.receive_ids:
            tx.send(can.Message(arbitration_id=frame_id, data=bytes(8), is_extended_id=False))
        received = []
        while (message := rx.recv(timeout=0.0 if received else RECV_TIMEOUT_S)) is not None:
            received.append((message.arbitration_id, message.is_extended_id))
    assert received == [(frame_id, False) for frame_id in decoder.receive_ids]


def test_any_bytes_like_payload_decodes(db):
    decoder = InputDecoder(db)
    encoder = make_encoder(db, "VehicleData")
    values = {"VehicleSpeed": 12.5, "AmbientTemp": 3.0}
    for wrap in (bytes, bytearray, memoryview):
        decoded = decoder.decode(encoder.frame_id, wrap(encoder.encode(values)), 0)
        assert decoded.status.usable
        assert decoded.values == pytest.approx(values)


@given(
    frame_id=st.sampled_from([0x100, 0x110, 0x120]),
    data=st.binary(min_size=0, max_size=64),
)
def test_decode_never_raises_on_any_bytes(db, frame_id, data):
    decoder = InputDecoder(db)
    decoded = decoder.decode(frame_id, data, 0)
    assert isinstance(decoded, Decoded)
    assert decoded.values == {} or decoded.status.usable
    assert sum(decoder.counters.values()) == 1


@given(st.data())
def test_encode_decode_is_within_half_a_step_anywhere_in_range(db, data):
    name = data.draw(st.sampled_from(INPUT_MESSAGES))
    signals = [s for s in db.get_message_by_name(name).signals if s.name in CONTRACT_SIGNALS[name]]
    values = {s.name: data.draw(st.floats(s.minimum, s.maximum, allow_nan=False)) for s in signals}
    encoder = make_encoder(db, name)
    decoded = InputDecoder(db).decode(encoder.frame_id, encoder.encode(values), 0)
    for s in signals:
        assert math.isclose(decoded.values[s.name], values[s.name], abs_tol=0.5 * s.scale + 1e-9)


# --- strict encoding ----------------------------------------------------------------------


def engine_values(**overrides: float) -> dict[str, float]:
    return {"EngineSpeed": 1500.0, "BMEP": 5.0, "EngineRunning": 1, **overrides}


@pytest.mark.parametrize(
    ("overrides", "signal", "text"),
    [
        ({"EngineSpeed": 16000.25}, "EngineSpeed", "outside 0..16000 rpm"),
        ({"BMEP": -10.01}, "BMEP", "outside -10..40 bar"),
        ({"EngineSpeed": math.nan}, "EngineSpeed", "outside"),
        ({"EngineSpeed": math.inf}, "EngineSpeed", "outside"),
        ({"EngineRunning": 2}, "EngineRunning", "outside 0..1"),
        ({"BMEP": "high"}, "BMEP", "not a number"),
        ({"EngineData_Counter": 3}, "EngineData_Counter", "counter and CRC are set by E2E"),
    ],
)
def test_encoding_is_strict_and_names_message_and_signal(db, overrides, signal, text):
    encoder = make_encoder(db, "EngineData")
    with pytest.raises(EncodeError, match=rf"EngineData\.{signal}: .*{text}") as raised:
        encoder.encode(engine_values(**overrides))
    assert (raised.value.message_name, raised.value.signal_name) == ("EngineData", signal)
    assert isinstance(raised.value, VtmsError)


def test_a_missing_signal_is_named(db):
    values = engine_values()
    del values["BMEP"]
    with pytest.raises(EncodeError, match=r"EngineData\.BMEP: missing"):
        make_encoder(db, "EngineData").encode(values)


def test_a_duty_above_100_percent_is_refused_but_mechanical_is_not(db):
    encoder = make_encoder(db, "CoolantData")
    values = {"CoolantTempEngineOut": 80.0, "CoolantPumpDuty": 100.5, "FanDuty": 0.0}
    with pytest.raises(EncodeError, match=r"CoolantData\.CoolantPumpDuty: value 100.5 outside"):
        encoder.encode(values)
    encoder.encode({**values, "CoolantPumpDuty": COOLANT_PUMP_MECHANICAL})


def test_the_counter_advances_per_frame_wraps_and_not_on_errors(db):
    encoder = make_encoder(db, "EngineData")
    counters = []
    for i in range(17):
        counters.append(encoder.encode(engine_values())[1] & 0x0F)
        if i == 3:
            with pytest.raises(EncodeError):
                encoder.encode(engine_values(EngineSpeed=-1.0))
    assert counters == [*range(15), 0, 1]


def test_output_messages_round_trip(db):
    temps_K = {
        "temp_stagnant_coolant_K": 105.04 + ZERO_DEGC_K,
        "temp_valve_bridge_K": 412.37 + ZERO_DEGC_K,
        "temp_coolant_engine_out_model_K": 92.5 + ZERO_DEGC_K,
        "temp_oil_K": -30.0 + ZERO_DEGC_K,
    }
    status_values = {
        "StagnantCoolantTempQual": Qualifier.VALID,
        "ValveBridgeTempQual": Qualifier.DEGRADED,
        "CoolantTempEngineOutModelQual": Qualifier.SUBSTITUTE,
        "OilTempModelQual": Qualifier.NOT_AVAILABLE,
        "ServiceMode": ServiceMode.FALLBACK,
        "FaultFlags": int(FaultFlag.LOOP_OVERRUN | FaultFlag.INPUT_COMBINATION_IMPLAUSIBLE),
        **to_dbc({"loop_lag_s": 0.01234})["VirtualTempStatus"],
    }
    for name, values in [
        ("VirtualTemps", to_dbc(temps_K)["VirtualTemps"]),
        ("VirtualTempStatus", status_values),
    ]:
        encoder = make_encoder(db, name)
        message = db.get_message_by_name(name)
        frame = encoder.encode(values)
        assert E2EChecker(e2e_data_id(message), 8).check(frame) is E2EStatus.INITIAL
        decoded = message.decode(frame, decode_choices=False)
        for signal, value in values.items():
            step = message.get_signal_by_name(signal).scale
            assert decoded[signal] == pytest.approx(value, abs=0.5 * step + 1e-9), signal
    assert decoded["LoopLag"] == pytest.approx(12.3)


def test_sigma_message_round_trip_with_not_available(db):
    message = db.get_message_by_name("VirtualTempSigma")
    assert (message.frame_id, message.cycle_time, e2e_data_id(message)) == (0x320, 100, 4896)
    na = not_available_value(message.get_signal_by_name("ValveBridgeTempSigma"))
    values = {
        "StagnantCoolantTempSigma": 0.0,
        "ValveBridgeTempSigma": na,
        "CoolantTempEngineOutModelSigma": 0.44,
        "OilTempModelSigma": 819.0,
    }
    frame = make_encoder(db, "VirtualTempSigma").encode(values)
    assert E2EChecker(e2e_data_id(message), 8).check(frame) is E2EStatus.INITIAL
    raw = message.decode(frame, decode_choices=False, scaling=False)
    assert raw["ValveBridgeTempSigma"] == 8191  # the documented NotAvailable raw value
    named = message.decode(frame)
    assert str(named["ValveBridgeTempSigma"]) == "NotAvailable"
    scaled = message.decode(frame, decode_choices=False)
    assert scaled["CoolantTempEngineOutModelSigma"] == pytest.approx(0.4)  # 0.1 K resolution
    assert scaled["OilTempModelSigma"] == pytest.approx(819.0)
    # The top of the range is a value; anything between it and NotAvailable is refused.
    with pytest.raises(EncodeError, match="ValveBridgeTempSigma"):
        make_encoder(db, "VirtualTempSigma").encode({**values, "ValveBridgeTempSigma": 819.05})
    with pytest.raises(EncodeError, match="OilTempModelSigma"):
        make_encoder(db, "VirtualTempSigma").encode({**values, "OilTempModelSigma": -0.1})


def test_si_conversions():
    si = si_inputs(
        {
            "EngineSpeed": 3000.0,
            "BMEP": 10.0,
            "EngineRunning": 0,
            "VehicleSpeed": 36.0,
            "AmbientTemp": -10.0,
            "FanDuty": 50.0,
            "FaultFlags": 3,  # not a physical signal: left out
        }
    )
    assert si == pytest.approx(
        {
            "engine_speed_rad_s": 100.0 * math.pi,
            "bmep_Pa": 1.0e6,
            "engine_running": False,
            "vehicle_speed_m_s": 10.0,
            "temp_ambient_K": 263.15,
            "fan_duty": 0.5,
        }
    )
    assert to_dbc({"engine_running": True, "fan_duty": 0.25}) == {
        "EngineData": {"EngineRunning": 1.0},
        "CoolantData": {"FanDuty": 25.0},
    }
    with pytest.raises(KeyError, match="temp_coolant_C"):
        to_dbc({"temp_coolant_C": 90.0})
