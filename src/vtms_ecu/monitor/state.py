"""What a bus carrying the service's outputs shows, from its frames alone (pure, time as data).

:class:`OutputMonitor` is fed every received frame with its time (``feed``) and gives a
:class:`Snapshot` at any time. Everything comes from the DBC, nothing from the service: the
output messages are those the DBC has sent by the service's node (``VTMS``); a temperature is
an output signal in degC, its qualifier the signal ``<name>Qual`` and its sigma ``<name>Sigma``
wherever they are; any other output signal is listed by name with its value table (so a new
signal shows up before this code knows it). Each output frame is checked as a receiver would
(AUTOSAR E2E profile 1): a rejected frame is counted by cause and its values are not shown.
A temperature whose message is older than ten cycle times is shown as stale.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass

from cantools.database import Database, Message, Signal

from vtms_ecu.canio.dbc import (
    ATTR_E2E_DATA_ID,
    OUTPUT_MESSAGES,
    counter_signal_name,
    crc_signal_name,
)
from vtms_ecu.canio.e2e import E2EChecker

__all__ = ["MessageRow", "OutputMonitor", "SignalRow", "Snapshot", "TempRow"]

_NS = 1_000_000_000
#: The service's node in the DBC: the messages it sends are its outputs.
SERVICE_NODE = "VTMS"
#: A message is stale after this many cycle times without a usable frame (the supervision's
#: input timeout is the same factor).
STALE_CYCLES = 10
#: Frame rates are counted over this window [ns].
RATE_WINDOW_NS = 5 * _NS
_TEMP_UNITS = ("degC", "°C")


@dataclass(frozen=True)
class TempRow:
    name: str
    value: float | None  # None: never received, or stale
    unit: str
    qualifier: str | None  # the value table's name; None: the DBC has no qualifier for it
    sigma: float | None
    sigma_unit: str
    history: tuple[float, ...]  # one sample per sample period, oldest first; NaN: no value


@dataclass(frozen=True)
class SignalRow:
    """Any other output signal: ServiceMode, FaultFlags, LoopLag, a new ``...Sigma``."""

    name: str
    value: float | None
    unit: str
    text: str | None  # the value table's name for the value, or the set bits' names


@dataclass(frozen=True)
class MessageRow:
    name: str
    frame_id: int
    rate_hz: float  # usable frames per second over the rate window
    expected_hz: float | None  # from GenMsgCycleTime
    age_s: float | None  # since the last usable frame; None: never
    used: int
    rejected: Mapping[str, int]  # E2E cause -> count
    protected: bool  # checked with E2E (the DBC gives its data ID and header)

    @property
    def stale(self) -> bool:
        if self.age_s is None:
            return True
        cycle_s = 1.0 / self.expected_hz if self.expected_hz else 1.0
        return self.age_s > STALE_CYCLES * cycle_s


@dataclass(frozen=True)
class Snapshot:
    t_ns: int
    temps: tuple[TempRow, ...]
    signals: tuple[SignalRow, ...]
    messages: tuple[MessageRow, ...]
    mode: str | None
    faults: tuple[str, ...] | None  # names of the set FaultFlags bits; None: never received
    history_period_s: float
    history_span_s: float  # what the histories hold when full

    @property
    def rejected(self) -> int:
        return sum(sum(m.rejected.values()) for m in self.messages)

    @property
    def used(self) -> int:
        return sum(m.used for m in self.messages)


class _Rx:
    """Receive state of one output message."""

    def __init__(self, message: Message) -> None:
        self.message = message
        self.header = {crc_signal_name(message.name), counter_signal_name(message.name)}
        names = {s.name for s in message.signals}
        attributes = message.dbc.attributes if message.dbc is not None else {}
        self.checker: E2EChecker | None = None
        if self.header <= names and ATTR_E2E_DATA_ID in attributes:
            data_id = int(attributes[ATTR_E2E_DATA_ID].value)
            self.checker = E2EChecker(data_id, message.length)
        self.values: dict[str, float] = {}
        self.last_ns: int | None = None
        self.first_ns: int | None = None
        self.times: deque[int] = deque()
        self.used = 0
        self.rejected: dict[str, int] = {}
        self.cycle_ns = int(message.cycle_time or 0) * 1_000_000

    def fresh(self, t_ns: int) -> bool:
        if self.last_ns is None:
            return False
        limit = STALE_CYCLES * (self.cycle_ns or _NS // 10)
        return t_ns - self.last_ns <= limit


def _is_bit_table(choices: Mapping[int, object]) -> bool:
    keys = [int(k) for k in choices if int(k) != 0]
    return len(keys) > 2 and all(k & (k - 1) == 0 for k in keys)


def _choice_text(signal: Signal, value: float) -> str | None:
    choices = signal.choices
    if not choices or not math.isfinite(value):
        return None
    raw = int(value)
    if _is_bit_table(choices):
        names = [str(name) for bit, name in choices.items() if int(bit) and raw & int(bit)]
        return ",".join(names) if names else str(choices.get(0, "none"))
    name = choices.get(raw)
    return None if name is None else str(name)


class OutputMonitor:
    """Feed frames (``feed``), read :meth:`snapshot`. One per receiving thread."""

    def __init__(
        self, db: Database, history_s: float = 300.0, history_period_s: float = 1.0
    ) -> None:
        messages = [m for m in db.messages if SERVICE_NODE in (m.senders or [])]
        if not messages:  # a DBC without node names: the contract's outputs
            messages = [db.get_message_by_name(n) for n in OUTPUT_MESSAGES]
        self._rx = {m.frame_id: _Rx(m) for m in messages if not m.is_extended_frame}
        signals: dict[str, tuple[_Rx, Signal]] = {}
        for rx in self._rx.values():
            for signal in rx.message.signals:
                if signal.name not in rx.header:
                    signals[signal.name] = (rx, signal)
        self._signals = signals
        self._temps = [
            name
            for name, (_rx, s) in signals.items()
            if (s.unit or "") in _TEMP_UNITS and not name.endswith(("Sigma", "Qual"))
        ]
        shown = set(self._temps)
        shown.update(f"{t}Qual" for t in self._temps)
        shown.update(f"{t}Sigma" for t in self._temps)
        self._others = [name for name in signals if name not in shown]
        self._period_ns = round(history_period_s * _NS)
        self._history_period_s = history_period_s
        size = max(1, round(history_s / history_period_s))
        self._history_span_s = size * history_period_s
        self._history = {name: deque[float](maxlen=size) for name in self._temps}
        self._next_sample_ns: int | None = None

    @property
    def receive_ids(self) -> tuple[int, ...]:
        """The output messages' IDs (standard), for receive filters."""
        return tuple(self._rx)

    @property
    def temperatures(self) -> tuple[str, ...]:
        return tuple(self._temps)

    def feed(self, frame_id: int, data: bytes, t_ns: int, is_extended: bool = False) -> bool:
        """One received frame at ``t_ns``; True if it was an output frame used. Never raises."""
        self._sample(t_ns)
        rx = None if is_extended else self._rx.get(frame_id)
        if rx is None:
            return False
        payload = bytes(data)
        if rx.checker is not None:
            status = rx.checker.check(payload)
            if not status.usable:
                rx.rejected[status.value] = rx.rejected.get(status.value, 0) + 1
                return False
        try:
            values = rx.message.decode(payload, decode_choices=False)
        except Exception:  # an unprotected message of the wrong length: cantools raises
            rx.rejected["undecodable"] = rx.rejected.get("undecodable", 0) + 1
            return False
        rx.values = {k: float(v) for k, v in values.items()}  # type: ignore[arg-type]
        rx.last_ns = t_ns
        if rx.first_ns is None:
            rx.first_ns = t_ns
        rx.used += 1
        rx.times.append(t_ns)
        return True

    def _value(self, name: str, t_ns: int) -> float | None:
        entry = self._signals.get(name)
        if entry is None:
            return None
        rx, _signal = entry
        if not rx.fresh(t_ns):
            return None
        return rx.values.get(name)

    def _sample(self, t_ns: int) -> None:
        if self._next_sample_ns is None:
            self._next_sample_ns = t_ns
        while self._next_sample_ns <= t_ns:
            for name, history in self._history.items():
                value = self._value(name, self._next_sample_ns)
                history.append(math.nan if value is None else value)
            self._next_sample_ns += self._period_ns

    def snapshot(self, t_ns: int) -> Snapshot:
        self._sample(t_ns)
        temps = []
        for name in self._temps:
            _rx, signal = self._signals[name]
            qual_name, sigma_name = f"{name}Qual", f"{name}Sigma"
            qualifier = None
            if qual_name in self._signals:
                q = self._value(qual_name, t_ns)
                q_signal = self._signals[qual_name][1]
                qualifier = "-" if q is None else (_choice_text(q_signal, q) or f"{q:g}")
            sigma_unit = ""
            if sigma_name in self._signals:
                sigma_unit = self._signals[sigma_name][1].unit or ""
            temps.append(
                TempRow(
                    name=name,
                    value=self._value(name, t_ns),
                    unit=signal.unit or "",
                    qualifier=qualifier,
                    sigma=self._value(sigma_name, t_ns),
                    sigma_unit=sigma_unit,
                    history=tuple(self._history[name]),
                )
            )
        signals = []
        mode: str | None = None
        faults: tuple[str, ...] | None = None
        for name in self._others:
            _rx, signal = self._signals[name]
            value = self._value(name, t_ns)
            text = None if value is None else _choice_text(signal, value)
            signals.append(SignalRow(name, value, signal.unit or "", text))
            if name == "ServiceMode" and value is not None:
                mode = text or f"{value:g}"
            if name == "FaultFlags" and value is not None:
                faults = tuple(n for n in (text or "").split(",") if n and int(value))
        return Snapshot(
            t_ns=t_ns,
            temps=tuple(temps),
            signals=tuple(signals),
            messages=tuple(self._message_row(rx, t_ns) for rx in self._rx.values()),
            mode=mode,
            faults=faults,
            history_period_s=self._history_period_s,
            history_span_s=self._history_span_s,
        )

    def _message_row(self, rx: _Rx, t_ns: int) -> MessageRow:
        while rx.times and rx.times[0] <= t_ns - RATE_WINDOW_NS:
            rx.times.popleft()
        window_ns = RATE_WINDOW_NS
        if rx.first_ns is not None:  # less than a window since the first frame
            window_ns = min(window_ns, t_ns - rx.first_ns + (rx.cycle_ns or _NS // 10))
        window_s = window_ns / _NS
        return MessageRow(
            name=rx.message.name,
            frame_id=rx.message.frame_id,
            rate_hz=len(rx.times) / window_s,
            expected_hz=_NS / rx.cycle_ns if rx.cycle_ns else None,
            age_s=None if rx.last_ns is None else (t_ns - rx.last_ns) / _NS,
            used=rx.used,
            rejected=dict(rx.rejected),
            protected=rx.checker is not None,
        )
