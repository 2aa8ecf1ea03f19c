"""The DBC as a public contract: names, timing, E2E attributes, scalings, packaging, errors."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import cantools
import pytest

from vtms_ecu.canio.dbc import (
    CONTRACT_SIGNALS,
    INPUT_MESSAGES,
    OUTPUT_MESSAGES,
    SIGMA_SIGNALS,
    contract_problems,
    counter_signal_name,
    crc_signal_name,
    default_dbc_path,
    e2e_data_id,
    load_database,
    not_available_value,
)
from vtms_ecu.canio.faults import FaultFlag, Qualifier, ServiceMode, enum_member_name
from vtms_ecu.errors import DbcError

REPO_DBC = Path(__file__).resolve().parents[2] / "dbc" / "vtms_ecu.dbc"

CYCLE_TIMES_MS = {
    "EngineData": 20,
    "VehicleData": 100,
    "CoolantData": 100,
    "VirtualTemps": 100,
    "VirtualTempStatus": 100,
    "VirtualTempSigma": 100,
}
UNITS = {
    "EngineSpeed": "rpm",
    "BMEP": "bar",
    "VehicleSpeed": "km/h",
    "AmbientTemp": "degC",
    "CoolantTempEngineOut": "degC",
    "CoolantPumpDuty": "%",
    "FanDuty": "%",
    "StagnantCoolantTemp": "degC",
    "ValveBridgeTemp": "degC",
    "CoolantTempEngineOutModel": "degC",
    "OilTempModel": "degC",
    "LoopLag": "ms",
    "StagnantCoolantTempSigma": "K",
    "ValveBridgeTempSigma": "K",
    "CoolantTempEngineOutModelSigma": "K",
    "OilTempModelSigma": "K",
}


def test_strict_cantools_load_of_the_repository_file():
    cantools.database.load_file(REPO_DBC, strict=True)


def test_cantools_dump_is_clean():
    result = subprocess.run(
        [sys.executable, "-W", "error", "-m", "cantools", "dump", str(REPO_DBC)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""
    assert "VirtualTempStatus" in result.stdout


def test_the_packaged_dbc_is_the_top_level_file():
    packaged = default_dbc_path()
    assert packaged.read_bytes() == REPO_DBC.read_bytes()
    if packaged.parents[2] == REPO_DBC.parents[1] / "src":  # a checkout: one source of truth
        assert packaged.is_symlink()
        assert packaged.resolve() == REPO_DBC
    assert load_database().messages  # the default path loads and validates


def test_every_contract_message_and_signal_is_declared(db):
    assert set(CONTRACT_SIGNALS) == {*INPUT_MESSAGES, *OUTPUT_MESSAGES}
    for name, payload in CONTRACT_SIGNALS.items():
        message = db.get_message_by_name(name)
        expected = {*payload, crc_signal_name(name), counter_signal_name(name)}
        assert {s.name for s in message.signals} == expected, name
        assert message.length == 8
        assert not message.is_extended_frame
        assert message.frame_id <= 0x7FF


def test_senders_and_receivers(db):
    for name in INPUT_MESSAGES:
        message = db.get_message_by_name(name)
        assert message.senders == ["VehicleECU"]
        assert all(s.receivers == ["VTMS"] for s in message.signals)
    for name in OUTPUT_MESSAGES:
        assert db.get_message_by_name(name).senders == ["VTMS"]


def test_cycle_times(db):
    for name, cycle_ms in CYCLE_TIMES_MS.items():
        message = db.get_message_by_name(name)
        assert message.cycle_time == cycle_ms
        assert message.dbc.attributes["GenMsgCycleTime"].value == cycle_ms


def test_e2e_data_ids_are_set_and_distinct(db):
    ids = [e2e_data_id(db.get_message_by_name(name)) for name in CONTRACT_SIGNALS]
    assert len(set(ids)) == len(ids)
    assert all(0 <= i <= 0xFFFF for i in ids)


def test_the_e2e_header_is_crc_in_byte_0_and_counter_in_the_low_nibble_of_byte_1(db):
    for name in CONTRACT_SIGNALS:
        message = db.get_message_by_name(name)
        crc = message.get_signal_by_name(crc_signal_name(name))
        counter = message.get_signal_by_name(counter_signal_name(name))
        assert (crc.start, crc.length, crc.byte_order) == (0, 8, "little_endian")
        assert (counter.start, counter.length, counter.byte_order) == (8, 4, "little_endian")
        assert counter.maximum == 14


def test_every_message_and_signal_has_a_comment_a_range_and_the_units(db):
    for message in db.messages:
        assert message.comment, message.name
        for signal in message.signals:
            assert signal.comment, signal.name
            assert signal.minimum is not None and signal.maximum is not None, signal.name
            assert signal.minimum < signal.maximum, signal.name
            assert (signal.unit or "") == UNITS.get(signal.name, ""), signal.name


def test_valve_bridge_reaches_400_degC_at_0_1_K_per_bit_or_finer(db):
    temps = db.get_message_by_name("VirtualTemps")
    for signal in temps.signals[2:]:
        assert signal.scale <= 0.1, signal.name
        assert signal.minimum <= -40.0, signal.name
    valve_bridge = temps.get_signal_by_name("ValveBridgeTemp")
    assert valve_bridge.maximum >= 400.0
    raw_max = (1 << valve_bridge.length) - 1
    assert raw_max * valve_bridge.scale + valve_bridge.offset >= valve_bridge.maximum


def test_bmep_is_signed_and_covers_motoring(db):
    bmep = db.get_message_by_name("EngineData").get_signal_by_name("BMEP")
    assert bmep.is_signed
    assert bmep.minimum < 0 < bmep.maximum


def test_coolant_pump_names_its_mechanical_value(db):
    pump = db.get_message_by_name("CoolantData").get_signal_by_name("CoolantPumpDuty")
    assert {int(raw): str(name) for raw, name in pump.choices.items()} == {255: "MechanicalPump"}
    assert "mechanical" in pump.comment


def test_status_value_tables_agree_with_the_enums(db):
    status = db.get_message_by_name("VirtualTempStatus")
    for name in (
        "StagnantCoolantTempQual",
        "ValveBridgeTempQual",
        "CoolantTempEngineOutModelQual",
        "OilTempModelQual",
    ):
        choices = status.get_signal_by_name(name).choices
        assert {int(k): enum_member_name(str(v)) for k, v in choices.items()} == {
            q.value: q.name for q in Qualifier
        }
    choices = status.get_signal_by_name("ServiceMode").choices
    assert {int(k): enum_member_name(str(v)) for k, v in choices.items()} == {
        m.value: m.name for m in ServiceMode
    }


def test_fault_flags_value_table_and_comment_agree_with_the_intflag(db):
    signal = db.get_message_by_name("VirtualTempStatus").get_signal_by_name("FaultFlags")
    assert signal.length == 24  # 21 faults, bits 21-23 reserved
    assert max(FaultFlag).bit_length() == len(FaultFlag) == 21  # one bit each, no gaps
    table = {int(k): str(v) for k, v in signal.choices.items()}
    assert table.pop(0) == "NoFault"
    assert {k: enum_member_name(v) for k, v in table.items()} == {
        f.value: f.name for f in FaultFlag
    }
    commented = dict(re.findall(r"^bit (\d+) (\w+):", signal.comment, flags=re.MULTILINE))
    assert {1 << int(bit): enum_member_name(name) for bit, name in commented.items()} == {
        f.value: f.name for f in FaultFlag
    }
    # And in bit order, bit 0 first.
    assert [int(bit) for bit in commented] == list(range(len(FaultFlag)))
    assert FaultFlag.ENGINE_DATA_TIMEOUT == 1
    assert FaultFlag.INPUT_COMBINATION_IMPLAUSIBLE == 1 << 15


def test_enum_member_name_keeps_acronyms_together():
    assert enum_member_name("EngineDataE2E") == "ENGINE_DATA_E2E"
    assert enum_member_name("BmepImplausible") == "BMEP_IMPLAUSIBLE"
    assert enum_member_name("NotAvailable") == "NOT_AVAILABLE"


# --- load_database errors ------------------------------------------------------------------


def edited_dbc(tmp_path: Path, edit) -> Path:
    path = tmp_path / "edited.dbc"
    path.write_text(edit(REPO_DBC.read_text()))
    return path


def test_missing_file(tmp_path):
    with pytest.raises(DbcError, match=r"DBC file not found: .*nowhere\.dbc"):
        load_database(tmp_path / "nowhere.dbc")


def test_directory_instead_of_a_file(tmp_path):
    with pytest.raises(DbcError, match="not a file"):
        load_database(tmp_path)


@pytest.mark.parametrize(
    "content", [b"", b"this is not a DBC\n", bytes(range(256)), b"BO_ 256 EngineData: 8\n"]
)
def test_garbage_file(tmp_path, content):
    path = tmp_path / "garbage.dbc"
    path.write_bytes(content)
    with pytest.raises(DbcError, match=r"cannot parse DBC file .*garbage\.dbc: invalid DBC syntax"):
        load_database(path)


def test_dbc_missing_a_signal(tmp_path):
    path = edited_dbc(
        tmp_path, lambda t: "\n".join(x for x in t.splitlines() if "FanDuty" not in x)
    )
    with pytest.raises(DbcError, match=r"does not fulfil .*: missing signal CoolantData\.FanDuty$"):
        load_database(path)


def test_dbc_missing_a_message(tmp_path):
    path = edited_dbc(tmp_path, lambda t: t.replace("BO_ 272 VehicleData:", "BO_ 272 VehicleInfo:"))
    with pytest.raises(DbcError, match=r"missing message VehicleData$"):
        load_database(path)


def test_dbc_missing_an_attribute(tmp_path):
    path = edited_dbc(tmp_path, lambda t: t.replace('BA_ "E2EDataID" BO_ 288 4384;\n', ""))
    with pytest.raises(DbcError, match="message CoolantData has no E2EDataID attribute"):
        load_database(path)
    path = edited_dbc(tmp_path, lambda t: t.replace('BA_ "GenMsgCycleTime" BO_ 256 20;\n', ""))
    with pytest.raises(DbcError, match="EngineData has no positive GenMsgCycleTime"):
        load_database(path)


def test_dbc_with_a_shared_data_id(tmp_path):
    path = edited_dbc(tmp_path, lambda t: t.replace("BO_ 272 4368;", "BO_ 272 4352;"))
    with pytest.raises(DbcError, match="E2EDataID 4352 is also used by EngineData"):
        load_database(path)


def test_dbc_with_a_moved_e2e_header(tmp_path):
    path = edited_dbc(
        tmp_path,
        lambda t: t.replace("EngineData_Counter : 8|4@1+", "EngineData_Counter : 52|4@1+"),
    )
    with pytest.raises(DbcError, match=r"EngineData\.EngineData_Counter must be .* at bit 8"):
        load_database(path)


def test_dbc_with_a_range_the_field_cannot_hold(tmp_path):
    path = edited_dbc(
        tmp_path,
        lambda t: t.replace(
            "FanDuty : 40|8@1+ (0.5,0) [0|100]", "FanDuty : 40|8@1+ (0.5,0) [0|200]"
        ),
    )
    with pytest.raises(DbcError, match=r"CoolantData\.FanDuty: physical bound 200 does not fit"):
        load_database(path)


def test_dbc_whose_fault_table_disagrees(tmp_path):
    path = edited_dbc(tmp_path, lambda t: t.replace('8192 "LoopOverrun"', '8192 "LoopOverflow"'))
    with pytest.raises(DbcError, match=r"FaultFlags value table .* does not match FaultFlag"):
        load_database(path)


def test_dbc_with_an_extra_output_signal(tmp_path):
    path = edited_dbc(
        tmp_path,
        lambda t: t.replace(
            ' SG_ LoopLag : 48|16@1+ (0.1,0) [0|6553.5] "ms" VehicleECU\n',
            ' SG_ LoopLag : 48|16@1+ (0.1,0) [0|6553.5] "ms" VehicleECU\n'
            ' SG_ Spare : 22|2@1+ (1,0) [0|3] "" VehicleECU\n',
        ),
    )
    with pytest.raises(DbcError, match=r"unexpected signal VirtualTempStatus\.Spare"):
        load_database(path)


def test_every_virtual_temperature_has_a_sigma_with_a_not_available_value(db):
    temps = db.get_message_by_name("VirtualTemps")
    sigma = db.get_message_by_name("VirtualTempSigma")
    assert set(SIGMA_SIGNALS) == {s.name for s in temps.signals[2:]}
    for temp_name, sigma_name in SIGMA_SIGNALS.items():
        temp, signal = temps.get_signal_by_name(temp_name), sigma.get_signal_by_name(sigma_name)
        # The same placement and resolution as the temperature it belongs to.
        assert (signal.start, signal.length, signal.scale) == (temp.start, temp.length, temp.scale)
        assert {int(k): str(v) for k, v in signal.choices.items()} == {8191: "NotAvailable"}
        assert not_available_value(signal) == pytest.approx(819.1)
        assert signal.maximum < not_available_value(signal)
        assert f"1-sigma of {temp_name};" in signal.comment


def test_dbc_whose_sigma_lacks_its_not_available_value(tmp_path):
    path = edited_dbc(
        tmp_path, lambda t: t.replace('VAL_ 800 ValveBridgeTempSigma 8191 "NotAvailable" ;\n', "")
    )
    with pytest.raises(DbcError, match=r"VirtualTempSigma\.ValveBridgeTempSigma must be in K .*"):
        load_database(path)


def test_the_repository_dbc_has_no_problems(db):
    assert contract_problems(db) == []
