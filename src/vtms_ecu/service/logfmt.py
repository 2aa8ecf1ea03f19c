"""Structured log lines (``event key=value ...``) and a per-cause rate limiter.

Time is data here too: the limiter takes ``t_ns`` from the caller's clock, so the core's
logging is as deterministic as the rest of it.
"""

from __future__ import annotations

import logging
from collections.abc import Hashable

__all__ = ["RateLimiter", "kv"]

_NS = 1_000_000_000


def _text(value: object) -> str:
    if isinstance(value, float):
        text = f"{value:.6g}"
    else:
        text = str(value)
    if not text or any(c.isspace() or c in '="' for c in text):
        return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return text


def kv(event: str, **fields: object) -> str:
    """``kv("frame_rejected", message="CoolantData", status="wrong_crc")`` ->
    ``frame_rejected message=CoolantData status=wrong_crc``."""
    return " ".join([event, *(f"{k}={_text(v)}" for k, v in fields.items())])


class RateLimiter:
    """At most one log line per cause per ``period_ns``; counts what it suppressed."""

    def __init__(self, logger: logging.Logger, period_ns: int = _NS) -> None:
        self._logger = logger
        self._period_ns = period_ns
        self._last: dict[Hashable, int] = {}
        self._suppressed: dict[Hashable, int] = {}

    def log(self, level: int, cause: Hashable, t_ns: int, event: str, **fields: object) -> bool:
        """Log unless ``cause`` was logged less than a period ago; True if it was logged."""
        if not self._logger.isEnabledFor(level):
            return False
        last = self._last.get(cause)
        if last is not None and t_ns - last < self._period_ns:
            self._suppressed[cause] = self._suppressed.get(cause, 0) + 1
            return False
        self._last[cause] = t_ns
        suppressed = self._suppressed.pop(cause, 0)
        if suppressed:
            fields["suppressed"] = suppressed
        self._logger.log(level, kv(event, **fields))
        return True
