"""Per-message protection: E2E profiles 2 and 5, SecOC-style authentication, key files."""

from __future__ import annotations

from pathlib import Path

import pytest
from user_bus import UserCar, secoc_map

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.canio.e2e import E2EStatus
from vtms_ecu.canio.faults import FaultFlag
from vtms_ecu.canio.protection import P02Spec, P05Spec, SecOcSpec
from vtms_ecu.canio.secoc import SecOcProtector
from vtms_ecu.errors import ConfigError
from vtms_ecu.inputmap import load_input_map, read_key_file
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.vehicle import load_vehicle

HERE = Path(__file__).parent
KEY = bytes(range(16))
MS = 1_000_000


def test_profile_2_counts_to_15_and_checks_one_data_id_per_counter():
    spec = P02Spec(tuple(range(10, 26)))
    tx, rx = spec.protector(8), spec.checker(8)
    frames = []
    for k in range(20):
        payload = bytearray(8)
        payload[2] = k
        tx.protect(payload)
        frames.append(bytes(payload))
    assert [f[1] & 0x0F for f in frames[:17]] == [*range(16), 0]
    assert rx.check(frames[0], {}) is E2EStatus.INITIAL
    assert all(rx.check(f, {}) is E2EStatus.OK for f in frames[1:17])  # wraps 15 -> 0
    assert rx.check(frames[16], {}) is E2EStatus.REPEATED
    assert rx.check(frames[18], {}) is E2EStatus.OK_SOME_LOST
    # Another message's data IDs: the CRC does not match.
    other = P02Spec(tuple(range(16))).protector(8)
    forged = bytearray(frames[19])
    other.protect(forged)
    assert rx.check(bytes(forged), {}) is E2EStatus.WRONG_CRC
    assert rx.check(frames[19][:7], {}) is E2EStatus.WRONG_LENGTH


def test_profile_5_has_a_16_bit_crc_and_an_8_bit_counter_at_its_offset():
    spec = P05Spec(0x1234, offset=2)
    tx, rx = spec.protector(8), spec.checker(8)
    frames = []
    for k in range(300):
        payload = bytearray(8)
        payload[6] = k % 256
        tx.protect(payload)
        frames.append(bytes(payload))
    assert rx.check(frames[0], {}) is E2EStatus.INITIAL
    assert all(rx.check(f, {}) is E2EStatus.OK for f in frames[1:300])  # wraps 255 -> 0
    flipped = bytearray(frames[5])
    flipped[7] ^= 0x80
    assert rx.check(bytes(flipped), {}) is E2EStatus.WRONG_CRC
    assert P05Spec(0x1235, offset=2).checker(8).check(frames[5], {}) is E2EStatus.WRONG_CRC


def secoc_pair(**kw) -> tuple[SecOcProtector, object]:
    spec = SecOcSpec(data_id=0x2A, key=KEY, **kw)
    return SecOcProtector(spec, 8), spec.checker(8)


def test_secoc_accepts_fresh_frames_and_rejects_replays_and_forgeries():
    tx, rx = secoc_pair()
    frames = [
        tx.secure(bytes([k % 256, k // 256, 2])) for k in range(600)
    ]  # 600 > 2**8: epochs roll over
    assert all(rx.check(f, {}) is E2EStatus.OK for f in frames[:300])
    assert rx.latest == 300
    # Recorded frames sent again: from the current epoch and from the one before.
    assert rx.check(frames[299], {}) is E2EStatus.REPLAYED
    assert rx.check(frames[120], {}) is E2EStatus.REPLAYED
    assert rx.check(frames[10], {}) is E2EStatus.REPLAYED
    # A payload changed in flight, a MAC forged without the key.
    tampered = bytearray(frames[300])
    tampered[0] ^= 0x01
    assert rx.check(bytes(tampered), {}) is E2EStatus.NOT_AUTHENTIC
    forged = bytes(frames[300][:5]) + b"\x00\x00\x00"
    assert rx.check(forged, {}) is E2EStatus.NOT_AUTHENTIC
    wrong_key = SecOcProtector(SecOcSpec(data_id=0x2A, key=bytes(16)), 8, freshness=300)
    assert rx.check(wrong_key.secure(b"\x05\x01\x02"), {}) is E2EStatus.NOT_AUTHENTIC
    assert rx.latest == 300  # nothing rejected moved the freshness
    # Frames lost (more than a whole epoch): found ahead, accepted once.
    assert rx.check(frames[599], {}) is E2EStatus.OK_SOME_LOST
    assert rx.check(frames[599], {}) is E2EStatus.REPLAYED


def test_secoc_freshness_carries_over_a_restart_through_its_file():
    tx, _ = secoc_pair()
    frames = [tx.secure(b"\x01\x02\x03") for _ in range(50)]
    _, rx = secoc_pair(freshness_start=40)
    assert rx.check(frames[30], {}) is E2EStatus.REPLAYED
    assert rx.check(frames[45], {}) is E2EStatus.OK_SOME_LOST


def test_key_file_must_be_the_users_alone(tmp_path):
    key = tmp_path / "secoc.key"
    key.write_text(KEY.hex() + "\n")
    key.chmod(0o640)
    with pytest.raises(ConfigError, match=r"accessible to others \(mode 640\); chmod 600"):
        read_key_file(key, "messages.X.key_file")
    key.chmod(0o600)
    assert read_key_file(key, "k") == KEY
    key.write_text("not a key")
    with pytest.raises(ConfigError, match="holds no AES key"):
        read_key_file(key, "k")
    with pytest.raises(ConfigError, match="cannot read"):
        read_key_file(tmp_path / "absent.key", "k")


def test_forged_and_replayed_coolant_frames_are_counted_flagged_and_never_used(tmp_path):
    """The attack of the issue, on an authenticated coolant message: replayed cold-start
    frames and forgeries are rejected, counted, flagged and never used."""
    db = load_database()
    core = ServiceCore(db, load_vehicle(), inputs=load_input_map(secoc_map(tmp_path), db))
    car = UserCar(coolant_degC=20.0)
    recorded: list[bytes] = []
    cool_id = car.db.get_message_by_name("SECURE_COOLANT").frame_id
    t = 0
    for k in range(3000):  # 30 s at 10 ms, the coolant warming: NORMAL
        t = k * 10 * MS
        car.coolant_degC = 20.0 + k // 100
        for f in car.frames(t):
            assert core.on_frame(f, t)
            if f.arbitration_id == cool_id:
                recorded.append(bytes(f.data))
        if k % 10 == 0:
            core.tick(t)
    assert core.status().mode.name == "NORMAL", core.status().faults
    temp_before = core.latest_inputs["temp_coolant_engine_out_K"]
    assert temp_before == pytest.approx(273.15 + 49.0)
    for k in range(3000, 3300):  # 3 s: the genuine sender silent, the attacker on the bus
        t = k * 10 * MS
        for f in car.frames(t):
            if f.arbitration_id != cool_id:
                core.on_frame(f, t)
        if k % 10 == 0:
            replayed = recorded[(k - 3000) // 10]  # the cold start, frame by frame
            assert not core.on_data(cool_id, replayed, t)
            forged = bytearray(car.secure_coolant())
            forged[0] = 80  # a hot coolant, the MAC kept
            assert not core.on_data(cool_id, bytes(forged), t + MS)
            core.tick(t)
    counters = core.counters()
    assert counters["rx.SECURE_COOLANT.replayed"] == 30
    assert counters["rx.SECURE_COOLANT.not_authentic"] == 30
    status = core.status()
    assert status.faults & FaultFlag.COOLANT_DATA_E2E
    assert status.mode.name == "DEGRADED"
    assert core.latest_inputs["temp_coolant_engine_out_K"] == temp_before


def test_the_service_saves_the_freshness_and_a_restart_rejects_the_old_frames(tmp_path):
    from vtms_ecu.service.inputs import save_freshness

    fv_file = tmp_path / "freshness.txt"
    path = secoc_map(tmp_path)
    path.write_text(path.read_text() + f'freshness_file = "{fv_file}"\n')
    db = load_database()
    car = UserCar()
    cool_id = car.db.get_message_by_name("SECURE_COOLANT").frame_id
    core = ServiceCore(db, load_vehicle(), inputs=load_input_map(path, db))
    frames = [car.secure_coolant() for _ in range(20)]
    for k, data in enumerate(frames):
        assert core.on_data(cool_id, data, k * 100 * MS)
    save_freshness(core.mapped_inputs)
    assert fv_file.read_text() == "20\n"
    assert oct(fv_file.stat().st_mode & 0o777) == "0o600"
    restarted = ServiceCore(db, load_vehicle(), inputs=load_input_map(path, db))
    assert not restarted.on_data(cool_id, frames[-1], 0)  # recorded before the restart
    assert restarted.counters()["rx.SECURE_COOLANT.replayed"] == 1
    assert restarted.on_data(cool_id, car.secure_coolant(), 1)
