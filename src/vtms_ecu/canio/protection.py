"""Per-message protection of received frames: the verdict before any value is used.

One spec per profile (frozen, built by the input map); ``spec.checker(length)`` gives the
receiver-side state machine with ``check(payload, raw) -> E2EStatus``, ``reset()`` and the
``statuses`` it can give (the receive counters it needs). ``raw`` is cantools' raw decoding
of the frame (for profiles that name DBC signals). Profiles:

* ``none``: every frame of the right message is used;
* ``e2e-p01``: AUTOSAR E2E profile 1 (:mod:`.e2e`, CRC byte 0, 4-bit counter 0..14);
* ``e2e-p02``: profile 2: CRC-8H2F in byte 0 over the payload and one of 16 data IDs chosen by
  the counter, 4-bit counter 0..15 in the low nibble of byte 1;
* ``e2e-p05``: profile 5: CRC-16 (little-endian) at ``offset`` over the payload and the
  16-bit data ID, 8-bit counter right after it;
* ``counter``: a counter and/or a checksum signal that the DBC names, the way opendbc's car
  DBCs do (``COUNTER``, ``CHECKSUM``), with an algorithm from :data:`CHECKSUMS`;
* ``secoc``: authenticated frames (:mod:`.secoc`, AES-CMAC with a freshness value).

CRCs come from the maintained ``autosar-e2e`` package; this module keeps the counters.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from e2e.crc import calculate_crc8, calculate_crc8_h2f
from e2e.p02 import e2e_p02_check, e2e_p02_protect
from e2e.p05 import e2e_p05_check, e2e_p05_protect

from .e2e import (
    COUNTER_MAX,
    DEFAULT_MAX_DELTA_COUNTER,
    E2EChecker,
    E2EProtector,
    E2EStatus,
    SequenceCheck,
)

__all__ = [
    "CHECKSUMS",
    "CounterSpec",
    "FrameCheck",
    "NoProtection",
    "P01Spec",
    "P02Protector",
    "P02Spec",
    "P05Protector",
    "P05Spec",
    "ProtectionSpec",
    "SecOcSpec",
    "checksum_value",
]

_SEQUENCE_STATUSES = (
    E2EStatus.INITIAL,
    E2EStatus.OK,
    E2EStatus.OK_SOME_LOST,
    E2EStatus.REPEATED,
    E2EStatus.WRONG_SEQUENCE,
)


class FrameCheck(Protocol):
    """Receiver side of one protection profile for one message."""

    statuses: tuple[E2EStatus, ...]

    def check(self, payload: bytes, raw: Mapping[str, float]) -> E2EStatus: ...

    def reset(self) -> None: ...


class _Unprotected:
    __slots__ = ()
    statuses: tuple[E2EStatus, ...] = (E2EStatus.OK,)

    def check(self, payload: bytes, raw: Mapping[str, float]) -> E2EStatus:
        return E2EStatus.OK

    def reset(self) -> None:
        pass


@dataclass(frozen=True)
class NoProtection:
    """Frames are used as they come (the bus itself is trusted)."""

    profile = "none"

    def checker(self, length: int) -> FrameCheck:
        return _Unprotected()


class _P01Check:
    """:class:`~vtms_ecu.canio.e2e.E2EChecker` behind the :class:`FrameCheck` interface."""

    __slots__ = ("_checker", "statuses")

    def __init__(self, checker: E2EChecker) -> None:
        self._checker = checker
        self.statuses = checker.statuses

    @property
    def last_counter(self) -> int | None:
        return self._checker.last_counter

    @property
    def max_delta_counter(self) -> int:
        return self._checker.max_delta_counter

    def check(self, payload: bytes, raw: Mapping[str, float]) -> E2EStatus:
        return self._checker.check(payload)

    def reset(self) -> None:
        self._checker.reset()


@dataclass(frozen=True)
class P01Spec:
    """AUTOSAR E2E profile 1, data-ID mode BOTH, header at the start of the payload."""

    data_id: int
    max_delta_counter: int = DEFAULT_MAX_DELTA_COUNTER
    profile = "e2e-p01"

    def checker(self, length: int) -> FrameCheck:
        return _P01Check(E2EChecker(self.data_id, length, self.max_delta_counter))

    def protector(self, length: int) -> E2EProtector:
        return E2EProtector(self.data_id, length)


class _P02Check:
    __slots__ = ("_data_ids", "_length", "_sequence")
    statuses = (*_SEQUENCE_STATUSES, E2EStatus.WRONG_CRC, E2EStatus.WRONG_LENGTH)

    def __init__(self, data_ids: bytes, length: int, max_delta: int) -> None:
        self._data_ids = data_ids
        self._length = length
        self._sequence = SequenceCheck(16, max_delta)

    def check(self, payload: bytes, raw: Mapping[str, float]) -> E2EStatus:
        if len(payload) != self._length:
            return E2EStatus.WRONG_LENGTH
        if not e2e_p02_check(payload, self._data_ids, length=self._length):
            return E2EStatus.WRONG_CRC
        return self._sequence.classify(payload[1] & 0x0F)

    def reset(self) -> None:
        self._sequence.reset()


class P02Protector:
    """Sender side of profile 2 (for simulators and tests): counter 0..15, then the CRC."""

    __slots__ = ("_counter", "_data_ids", "_length")

    def __init__(self, data_ids: bytes, length: int) -> None:
        self._data_ids = data_ids
        self._length = length
        self._counter = 0

    def protect(self, payload: bytearray) -> None:
        payload[1] = (payload[1] & 0xF0) | self._counter
        e2e_p02_protect(payload, self._data_ids, length=self._length, increment_counter=False)
        self._counter = (self._counter + 1) % 16


@dataclass(frozen=True)
class P02Spec:
    """AUTOSAR E2E profile 2: 16 data IDs (one per counter value)."""

    data_id_list: tuple[int, ...]
    max_delta_counter: int = DEFAULT_MAX_DELTA_COUNTER
    profile = "e2e-p02"

    def __post_init__(self) -> None:
        if len(self.data_id_list) != 16 or not all(0 <= x <= 255 for x in self.data_id_list):
            raise ValueError("profile 2 needs 16 data IDs of 0..255")

    def checker(self, length: int) -> FrameCheck:
        return _P02Check(bytes(self.data_id_list), length, self.max_delta_counter)

    def protector(self, length: int) -> P02Protector:
        return P02Protector(bytes(self.data_id_list), length)


class _P05Check:
    __slots__ = ("_data_id", "_length", "_offset", "_sequence")
    statuses = (*_SEQUENCE_STATUSES, E2EStatus.WRONG_CRC, E2EStatus.WRONG_LENGTH)

    def __init__(self, data_id: int, length: int, offset: int, max_delta: int) -> None:
        self._data_id = data_id
        self._length = length
        self._offset = offset
        self._sequence = SequenceCheck(256, max_delta)

    def check(self, payload: bytes, raw: Mapping[str, float]) -> E2EStatus:
        if len(payload) != self._length:
            return E2EStatus.WRONG_LENGTH
        if not e2e_p05_check(payload, self._data_id, length=self._length, offset=self._offset):
            return E2EStatus.WRONG_CRC
        return self._sequence.classify(payload[self._offset + 2])

    def reset(self) -> None:
        self._sequence.reset()


class P05Protector:
    """Sender side of profile 5 (for simulators and tests): counter 0..255, then the CRC."""

    __slots__ = ("_counter", "_data_id", "_length", "_offset")

    def __init__(self, data_id: int, length: int, offset: int) -> None:
        self._data_id = data_id
        self._length = length
        self._offset = offset
        self._counter = 0

    def protect(self, payload: bytearray) -> None:
        payload[self._offset + 2] = self._counter
        e2e_p05_protect(
            payload,
            self._data_id,
            length=self._length,
            offset=self._offset,
            increment_counter=False,
        )
        self._counter = (self._counter + 1) % 256


@dataclass(frozen=True)
class P05Spec:
    """AUTOSAR E2E profile 5: CRC-16 and an 8-bit counter at ``offset`` bytes."""

    data_id: int
    offset: int = 0
    max_delta_counter: int = DEFAULT_MAX_DELTA_COUNTER
    profile = "e2e-p05"

    def checker(self, length: int) -> FrameCheck:
        if not 0 <= self.offset <= length - 3:
            raise ValueError(f"profile 5 header at byte {self.offset} does not fit {length} bytes")
        return _P05Check(self.data_id, length, self.offset, self.max_delta_counter)

    def protector(self, length: int) -> P05Protector:
        return P05Protector(self.data_id, length, self.offset)


# --- counters and checksums of the opendbc kind ------------------------------------------------


def _others(payload: bytes, byte: int) -> bytes:
    return payload[:byte] + payload[byte + 1 :]


#: Checksum algorithm -> f(payload, checksum byte index, frame ID) -> the expected byte.
CHECKSUMS: dict[str, Callable[[bytes, int, int], int]] = {
    # XOR of every other byte.
    "xor8": lambda p, i, fid: _xor(_others(p, i)),
    # Sum of every other byte, modulo 256.
    "sum8": lambda p, i, fid: sum(_others(p, i)) & 0xFF,
    # Toyota: the sum of the other bytes, the two low bytes of the ID and the frame length.
    "toyota": lambda p, i, fid: (
        (sum(_others(p, i)) + (fid & 0xFF) + ((fid >> 8) & 0xFF) + len(p)) & 0xFF
    ),
    # SAE J1850 CRC-8 (autosar-e2e) over the other bytes in order.
    "crc8-j1850": lambda p, i, fid: calculate_crc8(_others(p, i)),
    # AUTOSAR CRC-8H2F (autosar-e2e) over the other bytes in order.
    "crc8-h2f": lambda p, i, fid: calculate_crc8_h2f(_others(p, i)),
}


def _xor(data: bytes) -> int:
    x = 0
    for b in data:
        x ^= b
    return x


def checksum_value(algorithm: str, payload: bytes, byte: int, frame_id: int) -> int:
    """The checksum byte ``algorithm`` expects at ``byte`` of ``payload`` (senders use it)."""
    return CHECKSUMS[algorithm](payload, byte, frame_id)


class _CounterCheck:
    __slots__ = (
        "_algorithm",
        "_checksum",
        "_checksum_byte",
        "_counter",
        "_frame_id",
        "_length",
        "_sequence",
        "statuses",
    )

    def __init__(self, spec: CounterSpec, length: int) -> None:
        self._length = length
        self._counter = spec.counter_signal
        self._checksum = spec.checksum_signal
        self._checksum_byte = spec.checksum_byte
        self._frame_id = spec.frame_id
        self._algorithm = CHECKSUMS[spec.checksum] if spec.checksum else None
        self._sequence = (
            SequenceCheck(1 << spec.counter_bits, spec.max_delta_counter)
            if spec.counter_signal
            else None
        )
        statuses = [E2EStatus.WRONG_LENGTH]
        if self._sequence is not None:
            statuses += _SEQUENCE_STATUSES
        else:
            statuses.append(E2EStatus.OK)
        if self._algorithm is not None:
            statuses.append(E2EStatus.WRONG_CHECKSUM)
        self.statuses = tuple(statuses)

    def check(self, payload: bytes, raw: Mapping[str, float]) -> E2EStatus:
        if len(payload) != self._length:
            return E2EStatus.WRONG_LENGTH
        if self._algorithm is not None:
            byte = self._checksum_byte
            if payload[byte] != self._algorithm(payload, byte, self._frame_id):
                return E2EStatus.WRONG_CHECKSUM
        if self._sequence is None:
            return E2EStatus.OK
        counter = raw.get(self._counter)  # type: ignore[arg-type]
        if counter is None:
            return E2EStatus.WRONG_LENGTH
        return self._sequence.classify(int(counter))

    def reset(self) -> None:
        if self._sequence is not None:
            self._sequence.reset()


@dataclass(frozen=True)
class CounterSpec:
    """A counter signal and/or an 8-bit, byte-aligned checksum signal named by the DBC."""

    frame_id: int
    counter_signal: str | None = None
    counter_bits: int = 4
    checksum_signal: str | None = None
    checksum_byte: int = 0
    checksum: str | None = None
    max_delta_counter: int = DEFAULT_MAX_DELTA_COUNTER
    profile = "counter"

    def checker(self, length: int) -> FrameCheck:
        return _CounterCheck(self, length)


@dataclass(frozen=True)
class SecOcSpec:
    """Authenticated frames: AES-CMAC over data ID, payload and freshness (:mod:`.secoc`).

    ``key`` holds the key bytes (read from the key file by the input map, never logged).
    """

    data_id: int
    key: bytes
    freshness_bits: int = 8
    mac_bits: int = 24
    #: The highest freshness value accepted before (from ``freshness_file``; 0: none yet).
    freshness_start: int = 0
    freshness_file: Path | None = None
    #: How many freshness epochs (2**freshness_bits values) ahead a frame may be found.
    epochs_ahead: int = 16
    profile = "secoc"

    def __repr__(self) -> str:  # the key must not reach a log line
        return (
            f"SecOcSpec(data_id={self.data_id}, freshness_bits={self.freshness_bits}, "
            f"mac_bits={self.mac_bits})"
        )

    def checker(self, length: int) -> FrameCheck:
        from .secoc import SecOcCheck

        return SecOcCheck(self, length)


ProtectionSpec = NoProtection | P01Spec | P02Spec | P05Spec | CounterSpec | SecOcSpec

# The counter range of profile 1, for the map's validation of max_delta_counter.
P01_COUNTER_MAX = COUNTER_MAX
