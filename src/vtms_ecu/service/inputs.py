"""The received frames of :class:`~vtms_ecu.service.core.ServiceCore`.

Per frame: the input map's decoder (:class:`~vtms_ecu.canio.mapped.MappedDecoder`: protection
verdict, cantools decoding, SI units), its small expressions (:mod:`.derive`), then the
supervisor's verdict. Nothing here raises on a payload: every frame is counted, a rejected
frame, an implausible or a missing ("not available") signal is logged rate-limited (by the
frame's time).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, MutableMapping
from dataclasses import dataclass
from pathlib import Path

import can

from vtms_ecu.canio.mapped import MappedDecoder
from vtms_ecu.canio.obd import ObdPoller, source_name
from vtms_ecu.inputmap import InputMap
from vtms_ecu.supervision.inputs import INPUT_GROUP
from vtms_ecu.supervision.supervisor import Supervisor
from vtms_ecu.vehicle import Vehicle

from .derive import Derivation
from .logfmt import RateLimiter

__all__ = [
    "RECEIVE_COUNTERS",
    "MappedInputs",
    "Receiver",
    "SourceValues",
    "save_freshness",
    "si_limits",
]

#: The counters that every :class:`Receiver` keeps (per message ones come on top).
RECEIVE_COUNTERS: tuple[str, ...] = (
    "rx.total",
    "rx.used",
    "rx.rejected",
    "rx.not_input",
    "rx.error_frame",
    "rx.remote_frame",
    "rx.fd_frame",
)


@dataclass(frozen=True, slots=True)
class SourceValues:
    """What one source (a message, a polled PID) delivered: model inputs in SI, if usable."""

    source: str
    t_ns: int
    usable: bool
    values: Mapping[str, object]
    missing: tuple[str, ...] = ()
    status: str = "ok"


class MappedInputs:
    """The input map's frame path without supervision: decoder, expressions (and polling).

    :meth:`on_data` gives the sources a frame delivered (None: not an input frame). The
    service's :class:`Receiver` and the calibration's CAN-log reader share it.
    """

    def __init__(self, input_map: InputMap, vehicle: Vehicle) -> None:
        self.input_map = input_map
        self.decoder = MappedDecoder(input_map.db, input_map.messages)
        self._derive = Derivation(input_map, vehicle)
        self._derive_needed = self._derive.needed
        self.poller: ObdPoller | None = None
        if input_map.obd is not None:
            from vtms_ecu.canio.obd import ObdPoller

            self.poller = ObdPoller(input_map.obd)

    def freshness(self) -> list[tuple[Path, int]]:
        """(freshness_file, highest accepted freshness) of each SecOC message that keeps one."""
        out = []
        for m in self.input_map.messages:
            spec = m.protection
            if spec.profile == "secoc" and spec.freshness_file is not None:  # type: ignore[union-attr]
                check = self.decoder.checker(m.name)
                out.append((spec.freshness_file, int(check.latest)))  # type: ignore[union-attr, attr-defined]
        return out

    def receive_ids(self) -> frozenset[int] | None:
        ids = self.decoder.receive_ids()
        if ids is not None and self.poller is not None:
            ids = ids | self.poller.response_ids
        return ids

    def can_filters(self) -> list[dict[str, int | bool]]:
        extra = self.poller.spec.can_filters() if self.poller is not None else []
        return [*self.decoder.can_filters(), *extra]

    def is_input(self, arbitration_id: int, is_extended: bool = False) -> bool:
        """True if a frame with this ID is one the map reads (a message or a poll response)."""
        poller = self.poller
        if poller is not None and poller.is_response(arbitration_id, is_extended):
            return True
        return self.decoder.is_input(arbitration_id, is_extended)

    def on_data(
        self, arbitration_id: int, data: bytes | bytearray, t_ns: int, is_extended: bool = False
    ) -> list[SourceValues] | None:
        poller = self.poller
        if poller is not None and poller.is_response(arbitration_id, is_extended):
            return [
                SourceValues(source_name(r.pid), t_ns, True, self._derive({r.quantity: r.value}))
                for r in poller.on_frame(arbitration_id, bytes(data), t_ns, is_extended)
            ]
        decoded = self.decoder.decode(arbitration_id, data, t_ns, is_extended)
        if decoded is None:
            return None
        usable = decoded.status.usable
        values = decoded.values
        if usable and self._derive_needed:
            values = self._derive(values)
        return [
            SourceValues(
                decoded.message, t_ns, usable, values, decoded.missing, decoded.status.value
            )
        ]


class Receiver:
    """Frames in: decode, check, hand the SI values to ``supervisor``; counts in ``count``
    (which holds every key of :attr:`counter_keys`)."""

    def __init__(
        self,
        input_map: InputMap,
        vehicle: Vehicle,
        supervisor: Supervisor,
        count: MutableMapping[str, int],
        limiter: RateLimiter,
    ) -> None:
        self.inputs = MappedInputs(input_map, vehicle)
        self.decoder = self.inputs.decoder
        self._supervisor = supervisor
        self._count = count
        self._limiter = limiter
        names = (*self.decoder.message_names, *input_map.sources())
        self._implausible = {name: f"rx.{name}.implausible" for name in dict.fromkeys(names)}
        # Only sources that can lack a value (J1939 fields) count "not available".
        self._missing = {
            m.name: f"rx.{m.name}.not_available"
            for m in input_map.messages
            if any(f.missing_from_raw is not None for f in m.signals)
        }
        #: Time of the last used frame of each input source [ns]; None: never.
        self._sources = tuple(input_map.sources())
        self.last_used_ns: dict[str, int | None] = dict.fromkeys(self._sources)
        #: The latest used value of each model input (SI), for replay's result table.
        self.latest: dict[str, object] = {}

    @property
    def counter_keys(self) -> tuple[str, ...]:
        return (*RECEIVE_COUNTERS, *self._implausible.values(), *self._missing.values())

    def restart(self, supervisor: Supervisor) -> None:
        """Start again with a new supervisor: E2E counters and last-used times forgotten."""
        self._supervisor = supervisor
        self.decoder.reset()
        self.last_used_ns = dict.fromkeys(self._sources)

    def on_frame(self, msg: can.Message, t_ns: int) -> bool:
        """Account for one received frame at ``t_ns``; True if its values were used."""
        if msg.is_error_frame:
            self._count["rx.error_frame"] += 1
            return False
        if msg.is_remote_frame:
            self._count["rx.remote_frame"] += 1
            return False
        return self.on_data(msg.arbitration_id, msg.data, t_ns, msg.is_extended_id, msg.is_fd)

    def on_data(
        self,
        arbitration_id: int,
        data: bytes | bytearray,
        t_ns: int,
        is_extended: bool = False,
        is_fd: bool = False,
    ) -> bool:
        """:meth:`on_frame` for a bare (ID, payload); never raises on any payload.

        The input messages are classic CAN frames: a CAN FD frame on an input ID is counted
        (``rx.fd_frame``) and rejected whatever its length, never decoded as a classic one.
        """
        count = self._count
        count["rx.total"] += 1
        if is_fd and self.inputs.is_input(arbitration_id, is_extended):
            count["rx.fd_frame"] += 1
            count["rx.rejected"] += 1
            self._limiter.log(
                logging.WARNING,
                ("fd", arbitration_id),
                t_ns,
                "frame_rejected",
                id=f"0x{arbitration_id:03X}",
                status="can_fd_on_classic_id",
            )
            return False
        delivered = self.inputs.on_data(arbitration_id, data, t_ns, is_extended)
        if delivered is None:
            count["rx.not_input"] += 1
            return False
        used = False
        for values in delivered:
            used = self.on_values(values) or used
        return used

    def on_values(self, delivered: SourceValues) -> bool:
        """One source's model inputs into the supervision; True if they were used."""
        count = self._count
        name, t_ns = delivered.source, delivered.t_ns
        if not delivered.usable:
            count["rx.rejected"] += 1
            self._supervisor.on_frame(name, t_ns, False, {})
            self._limiter.log(
                logging.WARNING,
                (name, delivered.status),
                t_ns,
                "frame_rejected",
                message=name,
                status=delivered.status,
            )
            return False
        si = delivered.values
        verdict = self._supervisor.on_frame(name, t_ns, True, si)  # type: ignore[arg-type]
        count["rx.used"] += 1
        if name in self.last_used_ns:
            self.last_used_ns[name] = t_ns
            self.latest.update(si)
        if delivered.missing:
            count[self._missing[name]] += 1  # only sources in _missing have missing values
            self._limiter.log(
                logging.WARNING,
                (name, "not_available"),
                t_ns,
                "signal_not_available",
                message=name,
                signals=",".join(delivered.missing),
            )
        if verdict.rejected_signals:
            count[self._implausible[name]] += 1
            self._limiter.log(
                logging.WARNING,
                (name, "implausible"),
                t_ns,
                "signal_implausible",
                message=name,
                signals=",".join(verdict.rejected_signals),
            )
        return True


def si_limits(input_map: InputMap) -> dict[str, tuple[float, float]]:
    """The DBC's physical range of each input the map takes straight from a signal, in SI."""
    limits: dict[str, tuple[float, float]] = {}
    for message in input_map.messages:
        dbc_message = input_map.db.get_message_by_name(message.name)
        for field in message.signals:
            if field.boolean or field.quantity not in _MODEL_INPUTS:
                continue
            signal = dbc_message.get_signal_by_name(field.signal)
            if signal.minimum is None or signal.maximum is None:
                continue
            bounds = sorted(
                float(x) * field.si_factor + field.si_offset
                for x in (signal.minimum, signal.maximum)
            )
            if all(math.isfinite(b) for b in bounds):
                limits[field.quantity] = (bounds[0], bounds[1])
    return limits


_MODEL_INPUTS = frozenset(INPUT_GROUP) - {"engine_running"}


def save_freshness(inputs: MappedInputs) -> None:
    """Write each SecOC message's highest accepted freshness to its file (atomically, 600),
    so that frames recorded before a restart stay rejected after it."""
    import os

    for path, value in inputs.freshness():
        tmp = path.with_name(path.name + ".tmp")
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(f"{value}\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
