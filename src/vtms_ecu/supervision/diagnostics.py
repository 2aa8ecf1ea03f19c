"""Diagnostic summary: how often and how long each fault and each mode was active.

:class:`FaultStatistics` is fed one (t_ns, faults, mode) sample per tick; each sample holds
until the next. :meth:`FaultStatistics.summary` gives a JSON-friendly dict (for replay results
and the daemon's final log line) and :meth:`FaultStatistics.log_line` a one-line digest.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from vtms_ecu.canio.faults import FaultFlag, ServiceMode

__all__ = ["FaultStatistics"]

_NS = 1_000_000_000
_BITS = tuple(FaultFlag)
# The bits as plain ints: this runs every tick, and enum flag arithmetic costs microseconds.
_BIT_VALUES = tuple((bit, int(bit)) for bit in _BITS)


@dataclass
class _Counter:
    occurrences: int = 0
    active_ns: int = 0
    first_ns: int | None = None
    last_ns: int | None = None


@dataclass
class FaultStatistics:
    """Occurrences (rising edges) and active time per fault bit, time per service mode."""

    _faults: dict[FaultFlag, _Counter] = field(
        init=False, default_factory=lambda: {bit: _Counter() for bit in _BITS}
    )
    _modes: dict[ServiceMode, int] = field(
        init=False, default_factory=lambda: dict.fromkeys(ServiceMode, 0)
    )
    _prev: tuple[int, FaultFlag, ServiceMode] | None = field(init=False, default=None)
    _start_ns: int | None = field(init=False, default=None)
    _paused_ns: int = field(init=False, default=0)
    _paused_at: int | None = field(init=False, default=None)
    ticks: int = 0

    def record(self, t_ns: int, faults: FaultFlag, mode: ServiceMode) -> None:
        """The state at ``t_ns``; a second record at the same ``t_ns`` replaces the first."""
        if self._start_ns is None:
            self._start_ns = t_ns
        if self._paused_at is not None:
            self._paused_ns += max(t_ns - self._paused_at, 0)
            self._paused_at = None
        prev = self._prev
        if prev is not None and prev[0] == t_ns:
            self._prev = (t_ns, faults, mode)
            return
        self._close(t_ns)
        self.ticks += 1
        now = int(faults)
        if now:  # most ticks have no fault: nothing to count
            before = int(prev[1]) if prev is not None else 0
            for bit, value in _BIT_VALUES:
                if now & value:
                    c = self._faults[bit]
                    if not before & value:
                        c.occurrences += 1
                        if c.first_ns is None:
                            c.first_ns = t_ns
                    c.last_ns = t_ns
        self._prev = (t_ns, faults, mode)

    def pause(self, t_ns: int) -> None:
        """The latest sample ends at ``t_ns``; the time until the next sample is not counted
        (a replay's discontinuity: the recording has nothing in it)."""
        self._close(t_ns)
        self._prev = None
        self._paused_at = t_ns

    def _close(self, t_ns: int) -> None:
        """Credit the previous sample with the time until ``t_ns``."""
        prev = self._prev
        if prev is None or t_ns <= prev[0]:
            return
        dt = t_ns - prev[0]
        self._modes[prev[2]] += dt
        active = int(prev[1])
        if active:
            for bit, value in _BIT_VALUES:
                if active & value:
                    self._faults[bit].active_ns += dt

    def summary(self, t_ns: int | None = None) -> dict[str, object]:
        """Counts and durations; ``t_ns`` credits the latest sample up to that time."""
        modes = dict(self._modes)
        active = {bit: c.active_ns for bit, c in self._faults.items()}
        prev = self._prev
        if t_ns is not None and prev is not None and t_ns > prev[0]:
            modes[prev[2]] += t_ns - prev[0]
            for bit in _BITS:
                if prev[1] & bit:
                    active[bit] += t_ns - prev[0]
        end = t_ns if t_ns is not None else (prev[0] if prev is not None else self._paused_at)
        duration_ns = end - self._start_ns if end is not None and self._start_ns is not None else 0
        duration_ns -= self._paused_ns
        faults = {
            _name(bit): {
                "occurrences": c.occurrences,
                "active_s": active[bit] / _NS,
                "first_s": (c.first_ns - self._start_ns) / _NS
                if c.first_ns is not None and self._start_ns is not None
                else None,
            }
            for bit, c in self._faults.items()
            if c.occurrences
        }
        return {
            "duration_s": duration_ns / _NS,
            "ticks": self.ticks,
            "mode_s": {mode.name.lower(): ns / _NS for mode, ns in modes.items()},
            "faults": faults,
        }

    def occurrences(self, bit: FaultFlag) -> int:
        return self._faults[bit].occurrences

    def log_line(self, t_ns: int | None = None) -> str:
        """One line: ``supervision: 3600.0 s; modes normal 3580.1 s; faults X 2x 20.1 s``."""
        s = self.summary(t_ns)
        modes = s["mode_s"]
        assert isinstance(modes, dict)
        faults = s["faults"]
        assert isinstance(faults, dict)
        mode_text = " ".join(f"{k} {v:.1f} s" for k, v in modes.items() if v)
        fault_text = (
            ", ".join(f"{k} {v['occurrences']}x {v['active_s']:.1f} s" for k, v in faults.items())
            or "none"
        )
        duration = s["duration_s"]
        return f"supervision: {duration:.1f} s; modes {mode_text or '-'}; faults {fault_text}"


def _name(bit: FaultFlag) -> str:
    """The DBC's CamelCase name of a bit: ENGINE_DATA_E2E -> EngineDataE2E."""
    return "".join(w if w.isupper() and len(w) <= 3 else w.capitalize() for w in _words(bit))


def _words(bit: FaultFlag) -> list[str]:
    name = bit.name or ""
    return [w if w in ("E2E",) else w.lower() for w in name.split("_")]
