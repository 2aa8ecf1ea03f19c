"""The received frames of :class:`~vtms_ecu.service.core.ServiceCore`.

Per frame: E2E check and decode (:class:`~vtms_ecu.canio.codec.InputDecoder`), SI conversion,
then the supervisor's verdict. Nothing here raises on a payload: every frame is counted, a
rejected frame or an implausible signal is logged rate-limited (by the frame's time).
"""

from __future__ import annotations

import logging
from collections.abc import MutableMapping

import can
from cantools.database import Database

from vtms_ecu.canio.codec import InputDecoder, si_inputs
from vtms_ecu.canio.dbc import INPUT_MESSAGES
from vtms_ecu.supervision.supervisor import INPUT_SIGNALS, Supervisor

from .logfmt import RateLimiter

__all__ = ["RECEIVE_COUNTERS", "Receiver", "si_limits"]

#: The counters that :class:`Receiver` keeps, in the order the core lists them.
RECEIVE_COUNTERS: tuple[str, ...] = (
    "rx.total",
    "rx.used",
    "rx.rejected",
    "rx.not_input",
    "rx.error_frame",
    "rx.remote_frame",
    "rx.fd_frame",
    *(f"rx.{m}.implausible" for m in INPUT_MESSAGES),
)


class Receiver:
    """Frames in: decode, check, hand the SI values to ``supervisor``; counts in ``count``
    (which holds every key of :data:`RECEIVE_COUNTERS`)."""

    def __init__(
        self,
        db: Database,
        supervisor: Supervisor,
        count: MutableMapping[str, int],
        limiter: RateLimiter,
    ) -> None:
        self.decoder = InputDecoder(db)
        self._input_ids = frozenset(self.decoder.receive_ids)
        self._supervisor = supervisor
        self._count = count
        self._limiter = limiter
        #: Time of the last used frame of each input message [ns]; None: never.
        self.last_used_ns: dict[str, int | None] = dict.fromkeys(INPUT_MESSAGES)

    def restart(self, supervisor: Supervisor) -> None:
        """Start again with a new supervisor: E2E counters and last-used times forgotten."""
        self._supervisor = supervisor
        self.decoder.reset()
        self.last_used_ns = dict.fromkeys(INPUT_MESSAGES)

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
        if is_fd and not is_extended and arbitration_id in self._input_ids:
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
        decoded = self.decoder.decode(arbitration_id, data, t_ns, is_extended)
        if decoded is None:
            count["rx.not_input"] += 1
            return False
        name = decoded.message
        if not decoded.status.usable:
            count["rx.rejected"] += 1
            self._supervisor.on_frame(name, t_ns, False, {})
            self._limiter.log(
                logging.WARNING,
                (name, decoded.status),
                t_ns,
                "frame_rejected",
                message=name,
                status=decoded.status.value,
            )
            return False
        verdict = self._supervisor.on_frame(name, t_ns, True, si_inputs(decoded.values))
        count["rx.used"] += 1
        self.last_used_ns[name] = t_ns
        if verdict.rejected_signals:
            count[f"rx.{name}.implausible"] += 1
            self._limiter.log(
                logging.WARNING,
                (name, "implausible"),
                t_ns,
                "signal_implausible",
                message=name,
                signals=",".join(verdict.rejected_signals),
            )
        return True


def si_limits(db: Database) -> dict[str, tuple[float, float]]:
    """The DBC's physical range of each input signal, in SI units."""
    limits: dict[str, tuple[float, float]] = {}
    wanted = {name for names in INPUT_SIGNALS.values() for name in names}
    for message_name in INPUT_MESSAGES:
        for signal in db.get_message_by_name(message_name).signals:
            lo = si_inputs({signal.name: signal.minimum})
            hi = si_inputs({signal.name: signal.maximum})
            for si_name, lo_value in lo.items():
                hi_value = hi[si_name]
                if si_name in wanted and _is_number(lo_value) and _is_number(hi_value):
                    limits[si_name] = (float(lo_value), float(hi_value))
    return limits


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)
