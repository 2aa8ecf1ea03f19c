"""Frames <-> DBC values, with the E2E verdict: the narrow CAN boundary of the service.

:class:`InputDecoder` turns a received frame into a :class:`Decoded` record whose values are only
filled when the E2E check accepts the frame; it never raises on any payload and counts every
frame by (message, status). :class:`FrameEncoder` encodes one message strictly (a value outside
the DBC range raises :class:`EncodeError` naming message and signal) and fills counter and CRC.
SI conversion lives in :mod:`vtms_ecu.canio.si` and is re-exported here.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import NoReturn

from cantools.database import Database, Message

from vtms_ecu.errors import DbcError, VtmsError

from .dbc import INPUT_MESSAGES, counter_signal_name, crc_signal_name, e2e_data_id
from .e2e import DEFAULT_MAX_DELTA_COUNTER, E2EProtector, E2EStatus
from .mapped import MappedDecoder, MessageSpec, SignalSpec
from .protection import FrameCheck, P01Spec
from .si import SI_NAMES, SiValue, si_inputs, to_dbc

__all__ = [
    "SI_NAMES",
    "STANDARD_ID_MASK",
    "Decoded",
    "EncodeError",
    "FrameEncoder",
    "InputDecoder",
    "SiValue",
    "make_encoder",
    "si_inputs",
    "to_dbc",
]

#: Mask of an 11-bit standard CAN identifier.
STANDARD_ID_MASK = 0x7FF


class EncodeError(VtmsError):
    """A value cannot be encoded: missing, unknown, not a number or outside the DBC range."""

    def __init__(self, message_name: str, signal_name: str, reason: str) -> None:
        super().__init__(f"cannot encode {message_name}.{signal_name}: {reason}")
        self.message_name = message_name
        self.signal_name = signal_name


@dataclass(frozen=True, slots=True)
class Decoded:
    """One received input frame.

    ``values`` holds the payload signals in DBC units by DBC name (no ``_CRC``/``_Counter``);
    it is empty unless ``status.usable``.
    """

    message: str
    t_ns: int
    status: E2EStatus
    values: Mapping[str, float]


def _message(db: Database, name: str) -> Message:
    try:
        return db.get_message_by_name(name)
    except KeyError:
        raise DbcError(f"the DBC has no message {name}") from None


class InputDecoder:
    """Decodes the input messages of the contract (EngineData, VehicleData, CoolantData).

    The contract's view of :class:`~vtms_ecu.canio.mapped.MappedDecoder`: every payload signal
    by its DBC name in DBC units, E2E profile 1 on each message. Frame IDs come from the DBC.
    One decoder per receiving thread (it holds E2E state).
    """

    def __init__(self, db: Database, *, max_delta_counter: int = DEFAULT_MAX_DELTA_COUNTER) -> None:
        specs = []
        for name in INPUT_MESSAGES:
            message = _message(db, name)
            header = (crc_signal_name(name), counter_signal_name(name))
            names = {signal.name for signal in message.signals}
            for signal_name in header:
                if signal_name not in names:
                    raise DbcError(f"message {name} has no E2E header signal {signal_name}")
            fields = tuple(
                SignalSpec(s.name, s.name, float(s.scale), float(s.offset))
                for s in message.signals
                if s.name not in header
            )
            protection = P01Spec(e2e_data_id(message), max_delta_counter)
            specs.append(
                MessageSpec(
                    name,
                    message.frame_id,
                    False,
                    message.length,
                    protection,
                    fields,
                    cycle_time_ns=int(message.cycle_time or 0) * 1_000_000 or None,
                )
            )
        self._decoder = MappedDecoder(db, tuple(specs))
        #: Live read-only view: frames seen so far by (message name, E2E status).
        self.counters: Mapping[tuple[str, E2EStatus], int] = self._decoder.counters

    @property
    def receive_ids(self) -> tuple[int, ...]:
        """The standard CAN IDs of the input messages, for kernel receive filters."""
        return tuple(sorted(self._decoder.receive_ids() or ()))

    def can_filters(self) -> list[dict[str, int | bool]]:
        """Receive filters in python-can's ``can_filters`` format (exact standard IDs)."""
        return self._decoder.can_filters()

    def checker(self, message_name: str) -> FrameCheck:
        """The E2E checker of one input message."""
        return self._decoder.checker(message_name)

    def reset(self, message_name: str | None = None) -> None:
        """Forget the E2E counter of one input message (after its timeout) or of all."""
        self._decoder.reset(message_name)

    def decode(
        self, arbitration_id: int, data: bytes, t_ns: int, is_extended: bool = False
    ) -> Decoded | None:
        """Check and decode one frame; None if it is not an input message. Never raises."""
        frame = self._decoder.decode(arbitration_id, data, t_ns, is_extended)
        if frame is None:
            return None
        return Decoded(frame.message, t_ns, frame.status, frame.values)  # type: ignore[arg-type]


class FrameEncoder:
    """Strict encoder of one message; the protector fills counter and CRC on each call.

    It keeps one signal dict to fill and the counter state: use one encoder per sending thread.
    """

    __slots__ = ("_checks", "_encode", "_frame", "_message", "_n_payload", "_protector")

    def __init__(self, db: Database, message_name: str, protector: E2EProtector) -> None:
        message = _message(db, message_name)
        header = (crc_signal_name(message_name), counter_signal_name(message_name))
        self._message = message
        self._protector = protector
        self._encode = message.encode
        self._frame: dict[str, float] = {signal.name: 0 for signal in message.signals}
        checks = []
        for signal in message.signals:
            if signal.name in header:
                continue
            lo, hi = signal.minimum, signal.maximum
            if lo is None or hi is None:
                raise DbcError(f"{message_name}.{signal.name} has no physical minimum/maximum")
            # Named values outside the range (e.g. CoolantPumpDuty "MechanicalPump") are allowed.
            special = frozenset(
                raw * signal.scale + signal.offset
                for raw in (signal.choices or {})
                if not lo <= raw * signal.scale + signal.offset <= hi
            )
            checks.append((signal.name, lo, hi, special, signal.unit or ""))
        self._checks = tuple(checks)
        self._n_payload = len(checks)

    @property
    def message_name(self) -> str:
        return str(self._message.name)

    @property
    def frame_id(self) -> int:
        return int(self._message.frame_id)

    @property
    def is_extended(self) -> bool:
        return bool(self._message.is_extended_frame)

    @property
    def signal_names(self) -> tuple[str, ...]:
        """The payload signals :meth:`encode` expects, in DBC order."""
        return tuple(check[0] for check in self._checks)

    def encode(self, values_in_dbc_units: Mapping[str, float]) -> bytes:
        """Encode all payload signals (DBC names and units), then set counter and CRC."""
        values = values_in_dbc_units
        if len(values) != self._n_payload:
            self._raise_for_names(values)
        frame = self._frame
        for name, lo, hi, special, unit in self._checks:
            try:
                value = values[name]
                in_range = lo <= value <= hi  # False for NaN
            except KeyError:
                self._raise_for_names(values)
            except TypeError:
                raise EncodeError(
                    self._message.name, name, f"value {value!r} is not a number"
                ) from None
            if not in_range and value not in special:
                raise EncodeError(
                    self._message.name, name, f"value {value!r} outside {lo}..{hi} {unit}".rstrip()
                )
            frame[name] = value
        payload = bytearray(self._encode(frame, True, False, False))
        self._protector.protect(payload)
        return bytes(payload)

    def _raise_for_names(self, values: Mapping[str, float]) -> NoReturn:
        expected = {check[0] for check in self._checks}
        missing = sorted(expected - set(values))
        if missing:
            raise EncodeError(
                self._message.name, missing[0], f"missing (missing signals: {missing})"
            )
        unknown = sorted(set(values) - expected)
        raise EncodeError(
            self._message.name,
            unknown[0],
            f"not a payload signal of the message (unknown: {unknown}); "
            "counter and CRC are set by E2E",
        )


def make_encoder(db: Database, message_name: str) -> FrameEncoder:
    """A :class:`FrameEncoder` with an E2E protector using the message's ``E2EDataID``."""
    message = _message(db, message_name)
    return FrameEncoder(db, message_name, E2EProtector(e2e_data_id(message), message.length))
