"""Frames of the user's DBC -> SI quantities with a verdict, as the input map says.

:class:`MappedDecoder` holds one receiver per mapped message (:class:`MessageSpec`, built and
validated by :mod:`vtms_ecu.inputmap`). Per frame: find the message by ID (a J1939 message by
its PGN, with the priority ignored and the source address filtered), decode the raw fields with
cantools (byte order, sign, multiplexing as the DBC says), let the message's protection judge
the frame, and only then turn the mapped fields into SI quantities: ``(raw * scale + offset)``
in the DBC's unit, then ``* si_factor + si_offset`` (:mod:`.units`). A J1939 field in its
"error" or "not available" raw range gives NaN and is listed in ``missing``: never a value.

It never raises on a payload and counts every frame by (message, status).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

from cantools.database import Database, Message

from .e2e import E2EStatus
from .protection import FrameCheck, ProtectionSpec

__all__ = [
    "J1939_PDU1_MASK",
    "J1939_PDU2_MASK",
    "MappedDecoder",
    "MappedFrame",
    "MessageSpec",
    "SignalSpec",
    "j1939_missing_from",
    "j1939_pgn",
]

STANDARD_ID_MASK = 0x7FF
EXTENDED_ID_MASK = 0x1FFFFFFF
#: Bits of a J1939 ID that name the PGN of a PDU2 (broadcast) / PDU1 (addressed) message.
J1939_PDU2_MASK = 0x03FFFF00
J1939_PDU1_MASK = 0x03FF0000
_SA_MASK = 0xFF
_NAN = math.nan
_EMPTY: Mapping[str, object] = MappingProxyType({})


def j1939_pgn(can_id: int) -> int:
    """The parameter group number of a 29-bit J1939 ID (destination address left out)."""
    pgn = (can_id >> 8) & 0x3FFFF
    if (pgn >> 8) & 0xFF < 240:  # PDU1: the PS field is a destination address
        pgn &= 0x3FF00
    return pgn


def j1939_missing_from(length_bits: int) -> int | None:
    """The smallest raw value of a J1939 field that is not a value (SAE J1939-71).

    A field of whole bytes is valid up to 0xFA in its top byte; 0xFB-0xFD are reserved
    indicators, 0xFE.. is "error" and 0xFF.. "not available". A 2- or 4-bit field uses its two
    top values (error, not available). A 1-bit field has no such range.
    """
    if length_bits >= 8:
        return 0xFB << (length_bits - 8)
    if length_bits >= 2:
        return (1 << length_bits) - 2
    return None


@dataclass(frozen=True, slots=True)
class SignalSpec:
    """One mapped DBC field and the SI quantity it yields."""

    quantity: str
    signal: str
    scale: float = 1.0  # DBC: physical = raw * scale + offset, in the DBC's unit
    offset: float = 0.0
    si_factor: float = 1.0  # SI = physical * si_factor + si_offset
    si_offset: float = 0.0
    boolean: bool = False  # physical >= 0.5 is True
    missing_from_raw: int | None = None  # raw >= this: not a value (J1939)
    none_raw: int | None = None  # raw meaning "no value" (None), e.g. a mechanical pump


@dataclass(frozen=True)
class MessageSpec:
    """One mapped message: identity, protection, fields, cycle time or timeout."""

    name: str
    frame_id: int
    is_extended: bool
    length: int
    protection: ProtectionSpec
    signals: tuple[SignalSpec, ...]
    cycle_time_ns: int | None = None  # the DBC's GenMsgCycleTime or the map's
    timeout_ns: int | None = None  # the map's; None: the supervision's timeout_cycles x cycle
    j1939: bool = False  # match by PGN, any priority
    source_address: int | None = None  # J1939: only frames from this source address

    @property
    def pgn(self) -> int:
        return j1939_pgn(self.frame_id)

    def can_filter(self) -> dict[str, int | bool]:
        """The kernel receive filter of this message (python-can ``can_filters`` entry)."""
        if not self.j1939:
            mask = EXTENDED_ID_MASK if self.is_extended else STANDARD_ID_MASK
            return {"can_id": self.frame_id, "can_mask": mask, "extended": self.is_extended}
        pgn = self.pgn
        mask = J1939_PDU1_MASK if (pgn >> 8) & 0xFF < 240 else J1939_PDU2_MASK
        can_id = pgn << 8
        if self.source_address is not None:
            mask |= _SA_MASK
            can_id |= self.source_address
        return {"can_id": can_id, "can_mask": mask, "extended": True}

    def receive_ids(self) -> frozenset[int] | None:
        """Every ID this message may arrive with; None if too many to list (PDU1 wildcards)."""
        if not self.j1939:
            return frozenset((self.frame_id,))
        pgn = self.pgn
        if (pgn >> 8) & 0xFF < 240:
            return None
        sources = range(256) if self.source_address is None else (self.source_address,)
        return frozenset((p << 26) | (pgn << 8) | sa for p in range(8) for sa in sources)


@dataclass(frozen=True, slots=True)
class MappedFrame:
    """One received mapped frame: SI quantities, only when ``status.usable``.

    ``values`` maps SI quantity names to floats, bools or None (a mechanical pump); a J1939
    field without a value is NaN there and named in ``missing``.
    """

    message: str
    t_ns: int
    status: E2EStatus
    values: Mapping[str, object]
    missing: tuple[str, ...] = ()


class _Receiver:
    __slots__ = ("check", "decode", "fields", "keys", "length", "mux", "name", "source_address")

    def __init__(self, message: Message, spec: MessageSpec) -> None:
        self.name = spec.name
        self.length = spec.length
        self.check: FrameCheck = spec.protection.checker(spec.length)
        self.mux = message.is_multiplexed()
        self.decode = message.decode if self.mux else message.decode_simple
        self.source_address = spec.source_address
        self.fields = tuple(
            (
                s.signal,
                s.quantity,
                s.scale,
                s.offset,
                s.si_factor,
                s.si_offset,
                s.boolean,
                s.missing_from_raw,
                s.none_raw,
            )
            for s in spec.signals
        )
        statuses = list(self.check.statuses)
        if E2EStatus.WRONG_LENGTH not in statuses:
            statuses.append(E2EStatus.WRONG_LENGTH)
        if self.mux:
            statuses.append(E2EStatus.DECODE_ERROR)
        self.keys = {status: (spec.name, status) for status in statuses}


class MappedDecoder:
    """Decodes the mapped messages of a user's DBC. One per receiving thread (it holds state)."""

    def __init__(self, db: Database, messages: tuple[MessageSpec, ...]) -> None:
        self._specs = messages
        self._exact: dict[tuple[int, bool], _Receiver] = {}
        self._by_pgn: dict[int, list[_Receiver]] = {}
        self._by_name: dict[str, _Receiver] = {}
        for spec in messages:
            receiver = _Receiver(db.get_message_by_name(spec.name), spec)
            self._by_name[spec.name] = receiver
            if spec.j1939:
                self._by_pgn.setdefault(spec.pgn, []).append(receiver)
            else:
                self._exact[spec.frame_id, spec.is_extended] = receiver
        self._counts: dict[tuple[str, E2EStatus], int] = {
            key: 0 for receiver in self._by_name.values() for key in receiver.keys.values()
        }
        #: Live read-only view: frames seen so far by (message name, status).
        self.counters: Mapping[tuple[str, E2EStatus], int] = MappingProxyType(self._counts)

    @property
    def message_names(self) -> tuple[str, ...]:
        return tuple(self._by_name)

    def receive_ids(self) -> frozenset[int] | None:
        """Every ID a mapped message may arrive with; None when that set is open-ended."""
        ids: set[int] = set()
        for spec in self._specs:
            more = spec.receive_ids()
            if more is None:
                return None
            ids |= more
        return frozenset(ids)

    def can_filters(self) -> list[dict[str, int | bool]]:
        return [spec.can_filter() for spec in self._specs]

    def reset(self, message_name: str | None = None) -> None:
        """Forget the counter state of one message (after its timeout) or of all."""
        if message_name is None:
            receivers = list(self._by_name.values())
        else:
            receiver = self._by_name.get(message_name)
            receivers = [receiver] if receiver is not None else []
        for r in receivers:
            r.check.reset()

    def checker(self, message_name: str) -> FrameCheck:
        return self._by_name[message_name].check

    def is_input(self, arbitration_id: int, is_extended: bool = False) -> bool:
        """True if a mapped message has this ID (the frame would be decoded)."""
        return self._find(arbitration_id, is_extended) is not None

    def _find(self, arbitration_id: int, is_extended: bool) -> _Receiver | None:
        receiver = self._exact.get((arbitration_id, is_extended))
        if receiver is not None or not is_extended or not self._by_pgn:
            return receiver
        candidates = self._by_pgn.get(j1939_pgn(arbitration_id))
        if candidates is None:
            return None
        sa = arbitration_id & _SA_MASK
        for r in candidates:
            if r.source_address is None or r.source_address == sa:
                return r
        return None

    def decode(
        self, arbitration_id: int, data: bytes, t_ns: int, is_extended: bool = False
    ) -> MappedFrame | None:
        """Check and decode one frame; None if no mapped message has its ID. Never raises."""
        receiver = self._find(arbitration_id, is_extended)
        if receiver is None:
            return None
        payload = bytes(data)
        try:
            if receiver.mux:
                raw = receiver.decode(payload, False, False, False, False, False)
            else:
                raw = receiver.decode(payload, False, False, False, False)
        except Exception:  # cantools raises several types for a frame it cannot decode
            wrong_length = len(payload) != receiver.length or not receiver.mux
            status = E2EStatus.WRONG_LENGTH if wrong_length else E2EStatus.DECODE_ERROR
            self._counts[receiver.keys[status]] += 1
            return MappedFrame(receiver.name, t_ns, status, _EMPTY)
        status = receiver.check.check(payload, raw)  # type: ignore[arg-type]
        self._counts[receiver.keys[status]] += 1
        if not status.usable:
            return MappedFrame(receiver.name, t_ns, status, _EMPTY)
        values: dict[str, object] = {}
        missing: list[str] = []
        for name, quantity, scale, offset, factor, si_offset, boolean, na, none in receiver.fields:
            r = raw.get(name)
            if r is None:
                continue  # another multiplexed page
            if na is not None and r >= na:
                values[quantity] = _NAN
                missing.append(quantity)
                continue
            if none is not None and r == none:
                values[quantity] = None
                continue
            physical = r * scale + offset
            values[quantity] = physical >= 0.5 if boolean else physical * factor + si_offset
        return MappedFrame(receiver.name, t_ns, status, values, tuple(missing))
