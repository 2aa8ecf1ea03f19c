"""OBD-II polling (SAE J1979 Service 01 over ISO 15765-4): requests out, PIDs in, in SI.

:class:`ObdPoller` asks the vehicle for the mapped PIDs and turns the answers into SI
quantities. Requests go to the functional address (0x7DF, or 29-bit 0x18DB33F1) as single
frames of up to six PIDs; answers come from 0x7E8-0x7EF (0x18DAF1xx) over ISO-TP, reassembled
by the maintained ``can-isotp`` package in user space (one transport layer per responder, its
flow control sent to the responder's physical address), so no kernel ISO-TP module is needed.

The poller first reads which PIDs the vehicle supports (PIDs 0x00/0x20/0x40 bitmaps) and
never asks for the others; without an answer it asks for every mapped PID after
:data:`DISCOVERY_ATTEMPTS`. A request group is due every ``1 / rate_hz``; one request is
outstanding at a time and the next goes out when the answer is complete or after
``response_timeout_ms`` (a missing answer, counted). A late answer is still used: a positive
response names its PIDs. An ECU that answers only part of a multi-PID request twice in a row
is asked one PID at a time from then on. Frames out of sequence, negative responses and
unparsable answers are counted and dropped.

Time is data: :meth:`ObdPoller.due` takes ``t_ns``; the transport's own timers (``can-isotp``
reads its clock for the consecutive-frame timeout) only matter for a broken sender, and the
answer timeout here supersedes them.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import can

from .units import KMH_TO_M_S, RPM_TO_RAD_S, ZERO_DEGC_K

__all__ = [
    "DISCOVERY_ATTEMPTS",
    "PIDS",
    "ObdPoller",
    "ObdSpec",
    "PidReading",
    "obd_input",
    "parse_obd",
    "parse_response",
    "source_name",
]

SERVICE = 0x01
POSITIVE = 0x41
NEGATIVE = 0x7F
SUPPORT_PIDS = (0x00, 0x20, 0x40)
DISCOVERY_ATTEMPTS = 3
_NS_PER_MS = 1_000_000


@dataclass(frozen=True)
class Pid:
    """One Service 01 PID: its data bytes and the SI quantity they give."""

    pid: int
    length: int
    quantity: str
    to_si: Callable[[bytes], float]
    text: str


def _u16(d: bytes) -> int:
    return (d[0] << 8) | d[1]


#: The PIDs vtms_ecu decodes (SAE J1979 formulas), by number.
PIDS: dict[int, Pid] = {
    p.pid: p
    for p in (
        Pid(0x04, 1, "load_fraction", lambda d: d[0] / 255.0, "calculated load value"),
        Pid(0x05, 1, "temp_coolant_engine_out_K", lambda d: d[0] - 40.0 + ZERO_DEGC_K,
            "engine coolant temperature"),
        Pid(0x0C, 2, "engine_speed_rad_s", lambda d: _u16(d) / 4.0 * RPM_TO_RAD_S,
            "engine speed"),
        Pid(0x0D, 1, "vehicle_speed_m_s", lambda d: d[0] * KMH_TO_M_S, "vehicle speed"),
        Pid(0x10, 2, "mdot_air_kg_s", lambda d: _u16(d) / 100.0 * 1e-3, "MAF air flow rate"),
        Pid(0x43, 2, "load_fraction", lambda d: _u16(d) / 255.0, "absolute load value"),
        Pid(0x46, 1, "temp_ambient_K", lambda d: d[0] - 40.0 + ZERO_DEGC_K,
            "ambient air temperature"),
        Pid(0x5C, 1, "temp_oil_K", lambda d: d[0] - 40.0 + ZERO_DEGC_K,
            "engine oil temperature"),
    )
}  # fmt: skip


def source_name(pid: int) -> str:
    """The supervision's source name of a polled PID (``OBD_0C``, as in rx.OBD_0C.implausible)."""
    return f"OBD_{pid:02X}"


@dataclass(frozen=True)
class ObdSpec:
    """The ``[obd]`` table of an input map (see docs/inputs.md)."""

    extended_ids: bool = False
    rate_hz: float = 5.0
    pids_per_request: int = 6
    response_timeout_ms: float = 100.0
    max_age_ms: float | None = None  # the supervision's timeout of a PID; None: 5 periods
    pids: tuple[int, ...] = ()  # filled by the inputs that name a PID

    @property
    def request_id(self) -> int:
        return 0x18DB33F1 if self.extended_ids else 0x7DF

    @property
    def response_ids(self) -> tuple[int, ...]:
        if self.extended_ids:
            return tuple(0x18DAF100 | ecu for ecu in range(0x00, 0x100))
        return tuple(range(0x7E8, 0x7F0))

    def physical_id(self, response_id: int) -> int:
        """Where the flow control for ``response_id``'s answers goes (the ECU's request ID)."""
        if self.extended_ids:
            return 0x18DA00F1 | ((response_id & 0xFF) << 8)
        return response_id - 8

    @property
    def age_limit_ns(self) -> int:
        ms = self.max_age_ms if self.max_age_ms is not None else 5000.0 / self.rate_hz
        return round(max(ms, self.response_timeout_ms) * _NS_PER_MS)

    def can_filters(self) -> list[dict[str, int | bool]]:
        if self.extended_ids:
            return [{"can_id": 0x18DAF100, "can_mask": 0x1FFFFF00, "extended": True}]
        return [{"can_id": 0x7E8, "can_mask": 0x7F8, "extended": False}]


def parse_obd(t: object) -> ObdSpec:
    """The ``[obd]`` table (a :class:`vtms_ecu.model.fields.Table`) as an :class:`ObdSpec`."""
    table = t  # duck-typed: the map's strict table reader
    spec = ObdSpec(
        extended_ids=table.boolean("extended_ids", default=False),  # type: ignore[attr-defined]
        rate_hz=table.number("rate_hz", 0.1, 50.0, default=5.0),  # type: ignore[attr-defined]
        pids_per_request=table.integer("pids_per_request", 1, 6, default=6),  # type: ignore[attr-defined]
        response_timeout_ms=table.number("response_timeout_ms", 10.0, 5000.0, default=100.0),  # type: ignore[attr-defined]
        max_age_ms=table.number("max_age_ms", 10.0, 600_000.0, default=-1.0),  # type: ignore[attr-defined]
    )
    table.finish()  # type: ignore[attr-defined]
    if spec.max_age_ms is not None and spec.max_age_ms < 0:
        spec = ObdSpec(spec.extended_ids, spec.rate_hz, spec.pids_per_request,
                       spec.response_timeout_ms, None)  # fmt: skip
    try:
        import isotp  # noqa: F401
    except ImportError:
        from vtms_ecu.errors import ConfigError

        raise ConfigError(
            "obd: polling needs the can-isotp package (pip install 'vtms-ecu[obd]')"
        ) from None
    return spec


def obd_input(t: object, quantity: str) -> int:
    """The PID an input names (``pid = 0x0C``), checked against what it must give."""
    from vtms_ecu.errors import ConfigError

    pid = t.integer("pid", 0x01, 0xFF)  # type: ignore[attr-defined]
    info = PIDS.get(pid)
    where = t.path("pid")  # type: ignore[attr-defined]
    if info is None:
        known = ", ".join(f"0x{p:02X} ({x.text})" for p, x in PIDS.items())
        raise ConfigError(f"{where}: PID 0x{pid:02X} is not decoded (known: {known})")
    if info.quantity != quantity:
        raise ConfigError(f"{where}: PID 0x{pid:02X} ({info.text}) gives no {quantity}")
    return pid


@dataclass(frozen=True, slots=True)
class PidReading:
    pid: int
    quantity: str
    value: float


def parse_response(payload: bytes) -> tuple[list[PidReading], bool]:
    """The readings of one Service 01 positive response; ``(readings, complete)``.

    ``complete`` is False when the payload is not a positive response or holds a PID of
    unknown length or too few bytes (the readings before it are still returned).
    """
    if len(payload) < 2 or payload[0] != POSITIVE:
        return [], False
    out: list[PidReading] = []
    i = 1
    while i < len(payload):
        pid = payload[i]
        if pid in SUPPORT_PIDS:
            length, quantity = 4, "supported"
        else:
            info = PIDS.get(pid)
            if info is None:
                return out, False
            length, quantity = info.length, info.quantity
        data = payload[i + 1 : i + 1 + length]
        if len(data) < length:
            return out, False
        if quantity == "supported":
            out.append(PidReading(pid, quantity, float(int.from_bytes(data, "big"))))
        else:
            out.append(PidReading(pid, quantity, PIDS[pid].to_si(bytes(data))))
        i += 1 + length
    return out, True


def supported_from_bitmap(base: int, bitmap: int) -> set[int]:
    """PIDs ``base+1 .. base+0x20`` flagged in a 32-bit support bitmap (MSB first)."""
    return {base + 1 + k for k in range(32) if bitmap & (1 << (31 - k))}


class _IsoTpLink:
    """One responder's ISO-TP receive path (``can-isotp``), fed with frames, flow control out."""

    def __init__(self, spec: ObdSpec, response_id: int, errors: list[str]) -> None:
        import isotp

        mode = (
            isotp.AddressingMode.Normal_29bits
            if spec.extended_ids
            else isotp.AddressingMode.Normal_11bits
        )
        address = isotp.Address(mode, txid=spec.physical_id(response_id), rxid=response_id)
        self._queue: deque[object] = deque()
        # Bounded: nobody sends flow control when a log is replayed.
        self.outgoing: deque[can.Message] = deque(maxlen=16)
        self._errors = errors
        logging.getLogger("vtms_ecu.isotp").setLevel(logging.CRITICAL)  # counted instead
        self._stack = isotp.TransportLayerLogic(
            rxfn=self._rx,
            txfn=self._tx,
            address=address,
            error_handler=lambda e: self._errors.append(type(e).__name__),
            params={
                "logger_name": "vtms_ecu.isotp",
                "tx_padding": 0xAA,
                "blocksize": 0,
                "stmin": 0,
                "rx_consecutive_frame_timeout": 1000,
            },
        )
        self._make = isotp.CanMessage

    def _rx(self, timeout: float) -> object | None:
        return self._queue.popleft() if self._queue else None

    def _tx(self, msg: object) -> None:
        self.outgoing.append(
            can.Message(
                arbitration_id=msg.arbitration_id,  # type: ignore[attr-defined]
                is_extended_id=msg.is_extended_id,  # type: ignore[attr-defined]
                data=bytes(msg.data),  # type: ignore[attr-defined]
            )
        )

    def feed(self, arbitration_id: int, data: bytes, is_extended: bool) -> list[bytes]:
        self._queue.append(
            self._make(arbitration_id, len(data), bytes(data), extended_id=is_extended)
        )
        self._stack.process()
        out = []
        while True:
            payload = self._stack.recv()
            if payload is None:
                return out
            out.append(bytes(payload))

    def reset(self) -> None:
        self._stack.reset()
        self._queue.clear()


class ObdPoller:
    """Service 01 polling state: :meth:`due` gives the frames to send, :meth:`on_frame` the
    readings of each received answer. Counters in :attr:`counters`."""

    def __init__(self, spec: ObdSpec) -> None:
        self.spec = spec
        self.wanted = tuple(spec.pids)
        self.supported: set[int] | None = None
        self._responses = frozenset(spec.response_ids)
        self._links: dict[int, _IsoTpLink] = {}
        self._errors: list[str] = []
        self._period_ns = round(1e9 / spec.rate_hz)
        self._timeout_ns = round(spec.response_timeout_ms * _NS_PER_MS)
        self._per_request = spec.pids_per_request
        self._groups: list[tuple[int, ...]] = []
        self._next_group = 0
        self._cycle_due_ns: int | None = None
        self._outstanding: tuple[int, ...] | None = None
        self._outstanding_since = 0
        self._discovery: list[int] = [0x00]
        self._discovery_tries = 0
        self._partial_answers = 0
        self.counters: dict[str, int] = {
            key: 0
            for key in (
                "obd.requests",
                "obd.answers",
                "obd.missing",
                "obd.late",
                "obd.negative",
                "obd.unparsable",
                "obd.isotp_errors",
                "obd.unsupported",
            )
        }
        self.pid_counts: dict[int, int] = dict.fromkeys(self.wanted, 0)

    @property
    def response_ids(self) -> frozenset[int]:
        return self._responses

    def is_response(self, arbitration_id: int, is_extended: bool) -> bool:
        return is_extended == self.spec.extended_ids and arbitration_id in self._responses

    def next_due_ns(self) -> int | None:
        """When :meth:`due` has something to send next (None: at the next call)."""
        if self._outstanding is not None:
            return self._outstanding_since + self._timeout_ns
        return self._cycle_due_ns

    # -- sending -------------------------------------------------------------------------
    def _request(self, pids: tuple[int, ...], t_ns: int) -> can.Message:
        self._outstanding = pids
        self._outstanding_since = t_ns
        self.counters["obd.requests"] += 1
        data = bytes([1 + len(pids), SERVICE, *pids]).ljust(8, b"\xaa")  # an ISO-TP single frame
        return can.Message(
            arbitration_id=self.spec.request_id, is_extended_id=self.spec.extended_ids, data=data
        )

    def _plan(self) -> None:
        pids = [p for p in self.wanted if self.supported is None or p in self.supported]
        self.counters["obd.unsupported"] = len(self.wanted) - len(pids)
        n = self._per_request
        self._groups = [tuple(pids[i : i + n]) for i in range(0, len(pids), n)]
        self._next_group = 0

    def due(self, t_ns: int) -> list[can.Message]:
        """The frames to send at ``t_ns``: flow control, then a request when one is due."""
        out: list[can.Message] = []
        for link in self._links.values():
            out += link.outgoing
            link.outgoing.clear()
        if self._outstanding is not None:
            if t_ns - self._outstanding_since < self._timeout_ns:
                return out
            self.counters["obd.missing"] += 1
            self._outstanding = None
            if self._discovery:
                self._discovery_tries += 1
                if self._discovery_tries >= DISCOVERY_ATTEMPTS:
                    self._discovery = []  # no bitmaps: ask for every mapped PID
                    self._plan()
        if self._discovery:
            out.append(self._request((self._discovery[0],), t_ns))
            return out
        if not self._groups:
            return out
        if self._next_group == 0:
            if self._cycle_due_ns is not None and t_ns < self._cycle_due_ns:
                return out
            if self._cycle_due_ns is None or t_ns - self._cycle_due_ns > self._period_ns:
                self._cycle_due_ns = t_ns  # late (or first): restart the grid
            self._cycle_due_ns += self._period_ns
        group = self._groups[self._next_group]
        self._next_group = (self._next_group + 1) % len(self._groups)
        out.append(self._request(group, t_ns))
        return out

    # -- receiving -----------------------------------------------------------------------
    def on_frame(
        self, arbitration_id: int, data: bytes, t_ns: int, is_extended: bool
    ) -> list[PidReading]:
        """The readings in the answer this frame completes (empty while an answer is under
        way, or for a broken one: counted). Never raises."""
        link = self._links.get(arbitration_id)
        if link is None:
            link = self._links[arbitration_id] = _IsoTpLink(self.spec, arbitration_id, self._errors)
        try:
            payloads = link.feed(arbitration_id, data, is_extended)
        except Exception:  # a frame can-isotp cannot take: counted, the link starts again
            self._errors.append("exception")
            link.reset()
            payloads = []
        if self._errors:
            self.counters["obd.isotp_errors"] += len(self._errors)
            self._errors.clear()
        readings: list[PidReading] = []
        for payload in payloads:
            readings += self._answer(payload, t_ns)
        return readings

    def _answer(self, payload: bytes, t_ns: int) -> list[PidReading]:
        if len(payload) >= 2 and payload[0] == NEGATIVE:
            self.counters["obd.negative"] += 1
            return []
        readings, complete = parse_response(payload)
        if not complete:
            self.counters["obd.unparsable"] += 1
        if not readings:
            return []
        self.counters["obd.answers"] += 1
        got = {r.pid for r in readings}
        outstanding = self._outstanding
        if outstanding is not None and got & set(outstanding):
            if t_ns - self._outstanding_since > self._timeout_ns:
                self.counters["obd.late"] += 1
            self._outstanding = None
            if set(outstanding) - got and len(outstanding) > 1:
                self._partial_answers += 1
                if self._partial_answers >= 2 and self._per_request > 1:
                    self._per_request = 1  # this ECU answers one PID per request
                    self._plan()
            else:
                self._partial_answers = 0
        elif outstanding is None or not got & set(outstanding):
            self.counters["obd.late"] += 1  # an answer to an earlier request
        values = []
        for r in readings:
            if r.quantity == "supported":
                self._learn(r.pid, int(r.value))
            elif r.pid in self.pid_counts:
                self.pid_counts[r.pid] += 1
                values.append(r)
        return values

    def _learn(self, base: int, bitmap: int) -> None:
        if self.supported is None:
            self.supported = set()
        self.supported |= supported_from_bitmap(base, bitmap)
        if self._discovery and self._discovery[0] == base:
            self._discovery.pop(0)
            nxt = base + 0x20
            if nxt in SUPPORT_PIDS and nxt in self.supported and any(p > nxt for p in self.wanted):
                self._discovery.insert(0, nxt)
        if not self._discovery:
            self._plan()
