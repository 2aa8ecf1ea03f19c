"""E2E profile 1: counter handling on both sides, every rejection, recovery."""

from __future__ import annotations

import pytest
from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check, e2e_p01_protect

from vtms_ecu.canio.e2e import COUNTER_MAX, E2EChecker, E2EProtector, E2EStatus

DATA_ID = 0x1100
LENGTH = 8


def frames(count: int, protector: E2EProtector | None = None) -> list[bytes]:
    protector = protector or E2EProtector(DATA_ID, LENGTH)
    result = []
    for i in range(count):
        payload = bytearray(LENGTH)
        payload[2] = i & 0xFF
        protector.protect(payload)
        result.append(bytes(payload))
    return result


def counter(frame: bytes) -> int:
    return frame[1] & 0x0F


def test_protector_counts_from_0_and_wraps_14_to_0():
    sent = frames(2 * (COUNTER_MAX + 1) + 1)
    assert [counter(f) for f in sent] == [*range(15), *range(15), 0]


def test_protector_keeps_the_high_nibble_of_byte_1_and_the_crc_is_profile_1():
    protector = E2EProtector(DATA_ID, LENGTH)
    payload = bytearray(LENGTH)
    payload[1] = 0xA0
    protector.protect(payload)
    assert payload[1] == 0xA0
    assert e2e_p01_check(payload, DATA_ID, data_id_mode=E2E_P01_DATAID_BOTH)
    # Masquerading: the same bytes do not pass under another data ID.
    assert not e2e_p01_check(payload, DATA_ID + 1, data_id_mode=E2E_P01_DATAID_BOTH)


def test_protector_rejects_a_payload_of_the_wrong_length():
    with pytest.raises(ValueError, match="8 bytes"):
        E2EProtector(DATA_ID, LENGTH).protect(bytearray(7))


@pytest.mark.parametrize(
    ("data_id", "length", "max_delta"),
    [(-1, 8, 2), (0x10000, 8, 2), (1, 1, 2), (1, 8, 0), (1, 8, 15)],
)
def test_bad_parameters_are_refused(data_id, length, max_delta):
    with pytest.raises(ValueError):
        E2EChecker(data_id, length, max_delta_counter=max_delta)


def test_a_continuous_stream_is_initial_then_ok_across_the_wrap():
    checker = E2EChecker(DATA_ID, LENGTH)
    statuses = [checker.check(f) for f in frames(40)]
    assert statuses[0] is E2EStatus.INITIAL
    assert set(statuses[1:]) == {E2EStatus.OK}


def test_default_tolerates_exactly_one_lost_frame():
    checker = E2EChecker(DATA_ID, LENGTH)
    assert checker.max_delta_counter == 2
    f = frames(10)
    assert checker.check(f[0]) is E2EStatus.INITIAL
    assert checker.check(f[2]) is E2EStatus.OK_SOME_LOST  # frame 1 lost
    assert checker.check(f[5]) is E2EStatus.WRONG_SEQUENCE  # frames 3, 4 lost
    assert checker.check(f[6]) is E2EStatus.OK  # resynchronised on counter 5


def test_lost_frames_across_the_wrap_count_modulo_15():
    checker = E2EChecker(DATA_ID, LENGTH, max_delta_counter=3)
    f = frames(20)
    checker.check(f[13])
    assert checker.check(f[16]) is E2EStatus.OK_SOME_LOST  # 13 -> 1: delta 3
    assert checker.check(f[17]) is E2EStatus.OK


def test_repeated_frame_is_rejected_and_the_stream_continues():
    checker = E2EChecker(DATA_ID, LENGTH)
    f = frames(3)
    checker.check(f[0])
    assert checker.check(f[0]) is E2EStatus.REPEATED
    assert checker.last_counter == 0
    assert checker.check(f[1]) is E2EStatus.OK


def test_a_stale_frame_a_full_cycle_later_is_repeated():
    # 15 frames later the counter is the same again: the checker cannot tell it from a repeat.
    checker = E2EChecker(DATA_ID, LENGTH)
    f = frames(16)
    checker.check(f[0])
    assert checker.check(f[15]) is E2EStatus.REPEATED


def test_wrong_crc_is_rejected_without_touching_the_counter():
    checker = E2EChecker(DATA_ID, LENGTH)
    f = frames(3)
    checker.check(f[0])
    corrupted = bytearray(f[1])
    corrupted[5] ^= 0x01
    assert checker.check(bytes(corrupted)) is E2EStatus.WRONG_CRC
    assert checker.last_counter == 0
    assert checker.check(f[1]) is E2EStatus.OK


def test_frame_of_another_data_id_is_a_wrong_crc():
    checker = E2EChecker(DATA_ID, LENGTH)
    (foreign,) = frames(1, E2EProtector(DATA_ID + 0x10, LENGTH))
    assert checker.check(foreign) is E2EStatus.WRONG_CRC


@pytest.mark.parametrize("length", [0, 1, 2, 7, 9, 64])
def test_wrong_length_is_rejected(length):
    checker = E2EChecker(DATA_ID, LENGTH)
    assert checker.check(bytes(length)) is E2EStatus.WRONG_LENGTH
    assert checker.last_counter is None


def test_counter_value_15_is_never_accepted():
    checker = E2EChecker(DATA_ID, LENGTH)
    payload = bytearray(LENGTH)
    payload[1] = 0x0F
    e2e_p01_protect(payload, DATA_ID, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False)
    # autosar-e2e's check already fails counter 15, so it shows up as a CRC error.
    assert not checker.check(bytes(payload)).usable
    assert checker.last_counter is None


def test_reset_makes_the_next_frame_initial():
    checker = E2EChecker(DATA_ID, LENGTH)
    f = frames(10)
    checker.check(f[0])
    checker.reset()
    assert checker.check(f[7]) is E2EStatus.INITIAL
    assert checker.check(f[8]) is E2EStatus.OK


def test_bytearray_and_memoryview_payloads_are_accepted():
    checker = E2EChecker(DATA_ID, LENGTH)
    f = frames(2)
    assert checker.check(bytearray(f[0])) is E2EStatus.INITIAL
    assert checker.check(memoryview(f[1])) is E2EStatus.OK


def test_usable_statuses():
    usable = {s for s in E2EStatus if s.usable}
    assert usable == {E2EStatus.INITIAL, E2EStatus.OK, E2EStatus.OK_SOME_LOST}
