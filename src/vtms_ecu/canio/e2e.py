"""AUTOSAR E2E profile 1 (data-ID mode BOTH) on the classic 8-byte frames of the DBC.

The header sits at the start of the payload: the CRC-8 in byte 0 and the alive counter (0..14)
in the low nibble of byte 1. The CRC itself comes from the maintained ``autosar-e2e`` package;
this module keeps the counter state on both sides.

Receiver classification (:class:`E2EChecker`), in the order of the checks:

* ``WRONG_LENGTH``   the payload is not exactly the protected length;
* ``WRONG_CRC``      the CRC over payload and data ID does not match;
* ``INITIAL``        first good frame after start or :meth:`E2EChecker.reset` (accepted);
* ``REPEATED``       same counter as the last accepted frame;
* ``OK``             counter advanced by exactly one;
* ``OK_SOME_LOST``   counter advanced by 2..``max_delta_counter`` (accepted);
* ``WRONG_SEQUENCE`` counter advanced by more than ``max_delta_counter``.

The invalid counter value 15 is already refused by autosar-e2e's check, so it shows up as
``WRONG_CRC`` (a defensive ``WRONG_SEQUENCE`` check stays behind it).

Only ``INITIAL``, ``OK`` and ``OK_SOME_LOST`` frames may be used. After ``WRONG_SEQUENCE`` with
a valid counter value the checker resynchronises on the received counter (as AUTOSAR's profile 1
does), so the next consecutive frame is ``OK`` again; after ``WRONG_CRC``, ``WRONG_LENGTH`` and
``REPEATED`` the last accepted counter is kept.

The default ``max_delta_counter`` is 2: one lost frame in a row is tolerated (``OK_SOME_LOST``),
two or more are not.
"""

from __future__ import annotations

from enum import Enum

from e2e.p01 import E2E_P01_DATAID_BOTH, e2e_p01_check, e2e_p01_protect

__all__ = [
    "COUNTER_MAX",
    "DEFAULT_MAX_DELTA_COUNTER",
    "E2EChecker",
    "E2EProtector",
    "E2EStatus",
    "SequenceCheck",
]

#: Largest alive-counter value of profile 1; it wraps from 14 to 0 (15 is never sent).
COUNTER_MAX = 14
_COUNTER_MODULO = COUNTER_MAX + 1
#: Default tolerated counter jump: 2, i.e. one lost frame.
DEFAULT_MAX_DELTA_COUNTER = 2
_CRC_BYTE = 0
_COUNTER_BYTE = 1
#: Profile 1 protects at most 240 bits.
_MAX_LENGTH = 30


class E2EStatus(Enum):
    """Verdict of :meth:`E2EChecker.check` on one received frame.

    ``usable`` is True for the statuses whose frames may be used (INITIAL, OK, OK_SOME_LOST).
    """

    usable: bool

    def __new__(cls, value: str, usable: bool) -> E2EStatus:
        member = object.__new__(cls)
        member._value_ = value
        member.usable = usable
        return member

    # Members are singletons: identity hashing is exact and much cheaper on the frame path.
    __hash__ = object.__hash__

    INITIAL = ("initial", True)
    OK = ("ok", True)
    OK_SOME_LOST = ("ok_some_lost", True)
    REPEATED = ("repeated", False)
    WRONG_SEQUENCE = ("wrong_sequence", False)
    WRONG_CRC = ("wrong_crc", False)
    WRONG_LENGTH = ("wrong_length", False)
    # Further verdicts of the other protection profiles (vtms_ecu.canio.protection).
    WRONG_CHECKSUM = ("wrong_checksum", False)
    NOT_AUTHENTIC = ("not_authentic", False)
    REPLAYED = ("replayed", False)
    DECODE_ERROR = ("decode_error", False)


def _check_args(data_id: int, length: int) -> None:
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"E2E profile 1 data ID must be 0..0xFFFF, got {data_id!r}")
    if not 2 <= length <= _MAX_LENGTH:
        raise ValueError(
            f"E2E profile 1 protected length must be 2..{_MAX_LENGTH} bytes, got {length!r}"
        )


class E2EProtector:
    """Sender side: writes the counter and the CRC of each outgoing payload in place.

    The first protected frame carries counter 0; each call advances it, wrapping 14 -> 0.
    """

    __slots__ = ("_counter", "_data_id", "_length")

    def __init__(self, data_id: int, length: int) -> None:
        _check_args(data_id, length)
        self._data_id = data_id
        self._length = length
        self._counter = 0

    @property
    def data_id(self) -> int:
        return self._data_id

    @property
    def counter(self) -> int:
        """The counter the next protected frame will carry."""
        return self._counter

    def reset(self) -> None:
        """Start again at counter 0."""
        self._counter = 0

    def protect(self, payload: bytearray) -> None:
        """Set counter and CRC of ``payload`` (exactly ``length`` bytes) in place."""
        if len(payload) != self._length:
            raise ValueError(f"E2E payload must be {self._length} bytes, got {len(payload)} bytes")
        counter = self._counter
        payload[_COUNTER_BYTE] = (payload[_COUNTER_BYTE] & 0xF0) | counter
        e2e_p01_protect(
            payload, self._data_id, data_id_mode=E2E_P01_DATAID_BOTH, increment_counter=False
        )
        self._counter = 0 if counter == COUNTER_MAX else counter + 1


class SequenceCheck:
    """The alive-counter rule of every counter profile here, for a counter ``0..modulo-1``.

    ``classify(counter)`` returns INITIAL (first after start or :meth:`reset`), REPEATED,
    OK (+1), OK_SOME_LOST (+2..``max_delta``) or WRONG_SEQUENCE (more), and resynchronises on
    the received counter except after REPEATED.
    """

    __slots__ = ("_last", "_max_delta", "_modulo")

    def __init__(self, modulo: int, max_delta: int) -> None:
        if not 1 <= max_delta < modulo:
            raise ValueError(f"max_delta_counter must be 1..{modulo - 1}, got {max_delta!r}")
        self._modulo = modulo
        self._max_delta = max_delta
        self._last: int | None = None

    @property
    def last(self) -> int | None:
        return self._last

    @property
    def max_delta(self) -> int:
        return self._max_delta

    def reset(self) -> None:
        self._last = None

    def classify(self, counter: int) -> E2EStatus:
        last = self._last
        if last is None:
            self._last = counter
            return E2EStatus.INITIAL
        delta = (counter - last) % self._modulo
        if delta == 0:
            return E2EStatus.REPEATED
        self._last = counter
        if delta == 1:
            return E2EStatus.OK
        if delta <= self._max_delta:
            return E2EStatus.OK_SOME_LOST
        return E2EStatus.WRONG_SEQUENCE


class E2EChecker:
    """Receiver side: classifies each frame and keeps the last accepted counter."""

    __slots__ = ("_buffer", "_data_id", "_length", "_sequence")

    #: The verdicts this checker can give (the receive counters it needs).
    statuses: tuple[E2EStatus, ...] = (
        E2EStatus.INITIAL,
        E2EStatus.OK,
        E2EStatus.OK_SOME_LOST,
        E2EStatus.REPEATED,
        E2EStatus.WRONG_SEQUENCE,
        E2EStatus.WRONG_CRC,
        E2EStatus.WRONG_LENGTH,
    )

    def __init__(
        self, data_id: int, length: int, max_delta_counter: int = DEFAULT_MAX_DELTA_COUNTER
    ) -> None:
        _check_args(data_id, length)
        if not 1 <= max_delta_counter <= COUNTER_MAX:
            raise ValueError(
                f"max_delta_counter must be 1..{COUNTER_MAX}, got {max_delta_counter!r}"
            )
        self._data_id = data_id
        self._length = length
        self._sequence = SequenceCheck(_COUNTER_MODULO, max_delta_counter)
        # autosar-e2e wants a writable buffer; copying into this one avoids an allocation.
        self._buffer = bytearray(length)

    @property
    def data_id(self) -> int:
        return self._data_id

    @property
    def max_delta_counter(self) -> int:
        return self._sequence.max_delta

    @property
    def last_counter(self) -> int | None:
        """Counter of the last accepted frame, None before the first one."""
        return self._sequence.last

    def reset(self) -> None:
        """Forget the last counter: the next good frame is ``INITIAL`` (after a timeout)."""
        self._sequence.reset()

    def check(self, payload: bytes) -> E2EStatus:
        """Classify one received payload; never raises on any bytes-like payload."""
        if len(payload) != self._length:
            return E2EStatus.WRONG_LENGTH
        buffer = self._buffer
        buffer[:] = payload
        if not e2e_p01_check(buffer, self._data_id, data_id_mode=E2E_P01_DATAID_BOTH):
            return E2EStatus.WRONG_CRC
        counter = buffer[_COUNTER_BYTE] & 0x0F
        if counter > COUNTER_MAX:
            return E2EStatus.WRONG_SEQUENCE
        return self._sequence.classify(counter)
