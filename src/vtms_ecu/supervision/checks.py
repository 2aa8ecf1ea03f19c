"""Building blocks of the plausibility checks: rate, frozen signal, debounce, hold.

Each is a small pure state machine fed with ``t_ns`` and a value; none reads a clock.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

__all__ = ["Debounce", "FrozenCheck", "Hold", "RateCheck", "RateLimit"]

_NS = 1_000_000_000


@dataclass(frozen=True)
class RateLimit:
    """The fastest plausible change of a signal: ``|dv| <= rate * dt + allowance``.

    The allowance covers the sensor's resolution and noise (a 1 K OBD-II step), so that
    consecutive samples never trip the check on quantisation alone. The window is how far back
    samples are compared: a jump spread over a few frames is caught as well as one in a frame.
    """

    rate_per_s: float
    allowance: float
    window_s: float = 1.0
    hold_s: float = 2.0  # how long the signal stays faulty after its last violation


@dataclass
class RateCheck:
    """Flags a value that moved faster than its :class:`RateLimit` allows.

    Every new value is compared with the oldest and the newest sample of the last
    ``window_s``; a violation is reported for that value only (the caller decides how long the
    fault holds). Values that violate are still remembered: after a genuine jump the new level
    is the reference.
    """

    limit: RateLimit
    _samples: deque[tuple[int, float]] = field(init=False, default_factory=deque)

    def update(self, t_ns: int, value: float) -> bool:
        """True if ``value`` at ``t_ns`` is an implausible jump."""
        lim = self.limit
        window_ns = round(lim.window_s * _NS)
        samples = self._samples
        while samples and t_ns - samples[0][0] > window_ns:
            samples.popleft()
        violation = False
        # The oldest sample catches a jump spread over the window, the newest one in a frame.
        for t_old, v_old in (samples[0], samples[-1]) if samples else ():
            if abs(value - v_old) > lim.rate_per_s * (t_ns - t_old) / _NS + lim.allowance:
                violation = True
                break
        samples.append((t_ns, value))
        return violation

    def reset(self) -> None:
        self._samples.clear()


@dataclass
class Hold:
    """A fault that stays active for ``hold_ns`` after its last occurrence."""

    hold_ns: int
    last_ns: int | None = None

    def trigger(self, t_ns: int) -> None:
        self.last_ns = t_ns

    def active(self, t_ns: int) -> bool:
        return self.last_ns is not None and t_ns - self.last_ns < self.hold_ns

    def clear(self) -> None:
        self.last_ns = None


@dataclass
class Debounce:
    """A condition becomes a fault after holding ``on_ns``; it heals after ``off_ns`` without."""

    on_ns: int
    off_ns: int
    active: bool = False
    _since_ns: int | None = None  # start of the current run of the opposite condition

    def update(self, t_ns: int, condition: bool) -> bool:
        """Feed the condition at ``t_ns``; returns whether the fault is active."""
        if condition == self.active:
            self._since_ns = None
            return self.active
        if self._since_ns is None:
            self._since_ns = t_ns
        if t_ns - self._since_ns >= (self.off_ns if self.active else self.on_ns):
            self.active = not self.active
            self._since_ns = None
        return self.active

    def reset(self) -> None:
        self.active = False
        self._since_ns = None


@dataclass
class FrozenCheck:
    """A measured value stuck while the model says it must move.

    Sampled at most once per ``sample_s``; over the last ``window_s`` the measurement is
    frozen when its span stays below ``sensor_span`` while the model's estimate of the same
    quantity spans more than ``model_span``. Samples are only taken while ``relevant`` (for the
    coolant sensor: while coolant flows past it); a gap in relevance restarts the window.
    """

    window_s: float
    sample_s: float
    sensor_span: float
    model_span: float
    _samples: deque[tuple[int, float, float]] = field(init=False, default_factory=deque)
    _cache: tuple[int, bool] | None = field(init=False, default=None)

    def update(self, t_ns: int, measured: float, model: float, relevant: bool = True) -> bool:
        samples = self._samples
        if not relevant:
            samples.clear()
            self._cache = None
            return False
        if samples and t_ns - samples[-1][0] < round(self.sample_s * _NS):
            return self.frozen(t_ns)
        if samples and t_ns - samples[-1][0] > round(4 * self.sample_s * _NS):
            samples.clear()  # a gap (no measurement): start over
        samples.append((t_ns, measured, model))
        while t_ns - samples[0][0] > round(self.window_s * _NS):
            samples.popleft()
        return self.frozen(t_ns)

    def frozen(self, t_ns: int) -> bool:
        """The verdict of the samples so far, at ``t_ns``."""
        samples = self._samples
        # Only a full window can say "frozen" (90 %: sampling is not exactly periodic).
        if not samples or t_ns - samples[0][0] < round(0.9 * self.window_s * _NS):
            return False
        if self._cache is not None and self._cache[0] == samples[-1][0]:
            return self._cache[1]
        meas = [s[1] for s in samples]
        model = [s[2] for s in samples]
        verdict = max(meas) - min(meas) < self.sensor_span and max(model) - min(model) > (
            self.model_span
        )
        self._cache = (samples[-1][0], verdict)
        return verdict

    def reset(self) -> None:
        self._samples.clear()
        self._cache = None
