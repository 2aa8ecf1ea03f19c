"""systemd notifications (``sd_notify``): READY=1, WATCHDOG=1, STOPPING=1, STATUS=...

The protocol is one datagram of ``KEY=VALUE`` lines to the AF_UNIX socket named by
``NOTIFY_SOCKET`` (a path, or an abstract name written with a leading ``@``). Without
``NOTIFY_SOCKET`` every call does nothing. The watchdog interval is half of
``WATCHDOG_USEC`` (when ``WATCHDOG_PID`` is unset or names this process), as systemd advises.
Sending never raises: a notification that cannot be delivered is logged once.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

__all__ = ["Notifier"]

_log = logging.getLogger(__name__)


class Notifier:
    """Notifications to the service manager named by the environment."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        environ = os.environ if env is None else env
        raw = environ.get("NOTIFY_SOCKET", "")
        self._address: str | None = None
        if raw.startswith("@"):
            self._address = "\0" + raw[1:]
        elif raw.startswith("/"):
            self._address = raw
        self._socket: socket.socket | None = None
        self._failed = False
        self.watchdog_interval_ns: int | None = None
        usec = environ.get("WATCHDOG_USEC", "")
        pid = environ.get("WATCHDOG_PID", "")
        if self._address and usec.isdigit() and int(usec) > 0 and pid in ("", str(os.getpid())):
            self.watchdog_interval_ns = int(usec) * 1000 // 2
        self._next_watchdog_ns: int | None = None

    @property
    def enabled(self) -> bool:
        return self._address is not None

    def notify(self, *lines: str) -> bool:
        """Send ``KEY=VALUE`` lines in one datagram; True if it was sent."""
        if self._address is None:
            return False
        try:
            if self._socket is None:
                self._socket = socket.socket(
                    socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC
                )
            self._socket.sendto("\n".join(lines).encode(), self._address)
        except OSError as exc:
            if not self._failed:
                _log.warning("sd_notify_failed socket=%r error=%r", self._address, str(exc))
                self._failed = True
            return False
        return True

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1", *([f"STATUS={status}"] if status else []))

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def watchdog(self, now_ns: int) -> bool:
        """Ping the watchdog if half its interval has passed since the last ping."""
        interval = self.watchdog_interval_ns
        if interval is None:
            return False
        if self._next_watchdog_ns is not None and now_ns < self._next_watchdog_ns:
            return False
        self._next_watchdog_ns = now_ns + interval
        return self.notify("WATCHDOG=1")

    def close(self) -> None:
        if self._socket is not None:
            self._socket.close()
            self._socket = None
