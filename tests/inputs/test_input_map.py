"""The input map: a user's DBC decoded into SI inputs, and every bad map a one-line error."""

from __future__ import annotations

import math
from pathlib import Path

import can
import cantools
import pytest
from user_bus import UserCar

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.canio.e2e import E2EStatus
from vtms_ecu.canio.protection import checksum_value
from vtms_ecu.cli.main import main
from vtms_ecu.errors import ConfigError
from vtms_ecu.inputmap import load_input_map
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.vehicle import load_vehicle

HERE = Path(__file__).parent
USER_DBC = HERE / "user_car.dbc"
USER_MAP = HERE / "user_car.toml"
S = 1_000_000_000
MS = 1_000_000


def degf_to_K(x: float) -> float:
    return (x - 32.0) * 5.0 / 9.0 + 273.15


@pytest.fixture(scope="module")
def user_db() -> cantools.database.Database:
    return cantools.database.load_file(USER_DBC)


def body_frame(db, counter: int, mph: float, ambient_F: float) -> bytes:
    message = db.get_message_by_name("BODY_STATUS")
    data = bytearray(
        message.encode(
            {"VehSpeedMph": mph, "AmbientF": ambient_F, "Counter": counter, "Checksum": 0}
        )
    )
    data[7] = checksum_value("toyota", bytes(data), 7, message.frame_id)
    return bytes(data)


def send_and_receive(frames: list[can.Message]) -> list[can.Message]:
    """The frames through python-can's virtual bus, as a receiver sees them."""
    with (
        can.Bus(interface="virtual", channel="vtms-inputs-map") as tx,
        can.Bus(interface="virtual", channel="vtms-inputs-map") as rx,
    ):
        for f in frames:
            tx.send(f)
        return [rx.recv(1.0) for _ in frames]


def test_the_contract_is_the_default_map():
    m = load_input_map()
    assert [x.name for x in m.messages] == ["EngineData", "VehicleData", "CoolantData"]
    assert {x.protection.profile for x in m.messages} == {"e2e-p01"}
    assert m.dbc_path is None  # the service's own DBC


def test_big_endian_signed_multiplexed_signals_in_other_units(user_db):
    """cantools decodes byte order, sign and pages; the map converts 1/min, degF, N.m, mph."""
    from vtms_ecu.service.inputs import MappedInputs

    vehicle = load_vehicle()
    mapped = MappedInputs(load_input_map(USER_MAP), vehicle)
    eng = user_db.get_message_by_name("ENG_STATUS")
    page0 = eng.encode({"Page": 0, "EngRPM": 2345.5, "CoolantF": 190.0})
    page1 = eng.encode({"Page": 1, "TorqueNm": -120.5, "OilPressure": 300.0})
    body = user_db.get_message_by_name("BODY_STATUS")
    frames = [
        can.Message(arbitration_id=eng.frame_id, is_extended_id=False, data=page0),
        can.Message(arbitration_id=eng.frame_id, is_extended_id=False, data=page1),
        can.Message(
            arbitration_id=body.frame_id,
            is_extended_id=True,
            data=body_frame(user_db, 0, 61.5, -13.0),
        ),
    ]
    got = []
    for f in send_and_receive(frames):
        (delivered,) = mapped.on_data(f.arbitration_id, f.data, 0, f.is_extended_id)
        assert delivered.usable
        got.append(delivered.values)
    assert got[0]["engine_speed_rad_s"] == pytest.approx(2345.5 * 2 * math.pi / 60, rel=1e-12)
    assert got[0]["temp_coolant_engine_out_K"] == pytest.approx(degf_to_K(190.0), rel=1e-12)
    assert got[0]["engine_running"] is True
    assert "bmep_Pa" not in got[0]  # the torque is on the other page
    displacement = vehicle.engine.displacement_m3
    assert got[1]["bmep_Pa"] == pytest.approx(4 * math.pi * -120.5 / displacement, rel=1e-12)
    assert set(got[1]) == {"bmep_Pa"}
    assert got[2]["vehicle_speed_m_s"] == pytest.approx(61.5 * 0.44704, rel=1e-9)
    assert got[2]["temp_ambient_K"] == pytest.approx(degf_to_K(-13.0), rel=1e-12)


def test_counter_and_checksum_of_the_opendbc_kind(user_db):
    from vtms_ecu.service.inputs import MappedInputs

    mapped = MappedInputs(load_input_map(USER_MAP), load_vehicle())
    fid = user_db.get_message_by_name("BODY_STATUS").frame_id
    good = [body_frame(user_db, c % 16, 50.0, 50.0) for c in range(4)]
    bad_sum = bytearray(good[3])
    bad_sum[7] ^= 0x01
    sequence = [
        (good[0], E2EStatus.INITIAL),
        (good[1], E2EStatus.OK),
        (good[1], E2EStatus.REPEATED),
        (bytes(bad_sum), E2EStatus.WRONG_CHECKSUM),
        (good[3], E2EStatus.OK_SOME_LOST),
        (good[3][:5], E2EStatus.WRONG_LENGTH),
    ]
    for data, expected in sequence:
        (delivered,) = mapped.on_data(fid, data, 0, True)
        assert delivered.status == expected.value
        assert delivered.usable is expected.usable
        if not expected.usable:
            assert dict(delivered.values) == {}
    # The same ID as an 11-bit frame is another frame: not an input.
    assert mapped.on_data(fid & 0x7FF, good[0], 0, False) is None


def test_a_core_runs_on_the_users_bus():
    """Frames of the user's DBC drive the daemon's core to NORMAL with valid outputs."""
    vehicle = load_vehicle()
    core = ServiceCore(load_database(), vehicle, inputs=load_input_map(USER_MAP))
    car = UserCar()
    for k in range(4000):  # 40 s at 10 ms
        t = k * 10 * MS
        for f in car.frames(t):
            core.on_frame(f, t)
        if k % 10 == 0:
            core.tick(t)
    status = core.status()
    assert status.mode.name == "NORMAL", status.faults  # pump and fan constants are no fault
    assert status.counters["rx.BODY_STATUS.ok"] == 399
    assert status.inputs["coolant_pump_duty"] is None
    assert status.inputs["fan_duty"] == 0.0
    assert status.inputs["temp_ambient_K"] == pytest.approx(293.15)


BAD_MAPS = {
    "no such message": (
        '[inputs.engine_speed]\nmessage = "NOPE"\nsignal = "EngRPM"',
        "inputs.engine_speed.message: the DBC has no message 'NOPE'",
    ),
    "no such signal": (
        '[inputs.engine_speed]\nmessage = "ENG_STATUS"\nsignal = "Rpm"',
        "inputs.engine_speed.signal: message ENG_STATUS has no signal 'Rpm'",
    ),
    "unknown unit": (
        '[inputs.vehicle_speed]\nmessage = "UNITLESS"\nsignal = "Speedish"',
        "UNITLESS.Speedish): unknown unit 'furlong/fortnight'",
    ),
    "unit of another quantity": (
        '[inputs.vehicle_speed]\nmessage = "ENG_STATUS"\nsignal = "OilPressure"',
        "ENG_STATUS.OilPressure): unit 'kPa' measures pressure, not speed",
    ),
    "no unit at all": (
        '[inputs.vehicle_speed]\nmessage = "UNITLESS"\nsignal = "NoUnit"',
        "UNITLESS.NoUnit): the DBC gives no unit",
    ),
    "a duplicate input": ("[inputs.fan]\nconstant_pct = 10", "not valid TOML"),
    "an unknown input": ('[inputs.oil_temp]\nmessage = "x"', "inputs.oil_temp: unknown input"),
    "a secoc profile without its key": (
        '[messages.BODY_STATUS]\nprotection = "secoc"\ndata_id = 7',
        "messages.BODY_STATUS.key_file: missing (profile secoc needs a key)",
    ),
    "a profile 1 without data ID": (
        '[messages.BODY_STATUS]\nprotection = "e2e-p01"',
        "messages.BODY_STATUS.data_id: missing",
    ),
    "no cycle time": (
        '[inputs.vehicle_speed]\nmessage = "UNITLESS"\nsignal = "Speedish"\nunit = "km/h"',
        "messages.UNITLESS: the DBC gives UNITLESS no cycle time",
    ),
}


def _variant(tmp_path: Path, change: str, replace: bool = True) -> Path:
    """The user map with the tables named in ``change`` replaced by (or, ``replace`` False,
    added as) ``change``."""
    text = USER_MAP.read_text()
    for header in [line for line in change.splitlines() if line.startswith("[")]:
        start = text.find(header + "\n")
        if start >= 0 and replace:
            end = text.find("\n[", start + 1)
            text = text[:start] + text[end + 1 if end >= 0 else len(text) :]
    path = tmp_path / "map.toml"
    (tmp_path / "user_car.dbc").write_bytes(USER_DBC.read_bytes())
    path.write_text(text + "\n" + change + "\n")
    return path


@pytest.mark.parametrize("case", sorted(BAD_MAPS))
def test_a_bad_map_is_one_line_naming_the_key(tmp_path, case):
    change, expected = BAD_MAPS[case]
    path = _variant(tmp_path, change, replace=case != "a duplicate input")
    with pytest.raises(ConfigError) as info:
        load_input_map(path)
    text = str(info.value)
    assert expected in text
    assert "\n" not in text.strip() or "TOML" in text


def test_the_cli_says_it_in_one_line_and_exits_2(tmp_path, capsys):
    path = _variant(tmp_path, BAD_MAPS["unknown unit"][0])
    code = main(["run", "--interface", "virtual", "--channel", "x", "--inputs", str(path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert len(err) == 1 and err[0].startswith("error: input map ")


def test_doctor_checks_the_map_against_its_dbc(tmp_path, capsys):
    path = _variant(tmp_path, BAD_MAPS["no such signal"][0])
    code = main(["doctor", "--set", "interface=virtual", "--inputs", str(path)])
    out = capsys.readouterr().out
    assert code == 5
    assert "FAIL  inputs" in out and "has no signal 'Rpm'" in out
    assert main(["doctor", "--set", "interface=virtual", "--inputs", str(USER_MAP)]) == 0
