"""A stand-in for systemd's side of sd_notify: a datagram socket at NOTIFY_SOCKET.

Each datagram is ``KEY=VALUE`` lines; the kernel adds the sender's credentials
(SO_PASSCRED), so a test can check that the notifications come from the main process, which
is what ``NotifyAccess=main`` in the unit requires.
"""

from __future__ import annotations

import socket
import struct
import time
from pathlib import Path

__all__ = ["Notification", "NotifyListener"]

Notification = tuple[float, int, dict[str, str]]  # (monotonic arrival, sender pid, fields)


class NotifyListener:
    """Bind an AF_UNIX datagram socket at ``path`` and read notifications from it."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)

    def receive(self, timeout_s: float) -> Notification | None:
        """The next notification, or None after ``timeout_s``."""
        self.sock.settimeout(max(timeout_s, 1e-3))
        try:
            data, ancillary, _, _ = self.sock.recvmsg(4096, socket.CMSG_SPACE(12))
        except TimeoutError:
            return None
        now = time.monotonic()
        pid = -1
        for level, kind, payload in ancillary:
            if level == socket.SOL_SOCKET and kind == socket.SCM_CREDENTIALS:
                pid = struct.unpack("iII", payload[:12])[0]
        fields = dict(line.split("=", 1) for line in data.decode().splitlines() if "=" in line)
        return now, pid, fields

    def wait_for(self, key: str, timeout_s: float) -> tuple[Notification, list[Notification]]:
        """The first notification carrying ``key`` and every one received before it."""
        before: list[Notification] = []
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            got = self.receive(left)
            if got is None:
                break
            if key in got[2]:
                return got, before
            before.append(got)
        raise AssertionError(f"no {key} within {timeout_s} s (got {[b[2] for b in before]})")

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> NotifyListener:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
