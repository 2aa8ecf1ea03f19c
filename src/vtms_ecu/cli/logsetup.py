"""Where the log goes: plain lines on stderr, or journald's own form under systemd.

Under systemd (``JOURNAL_STREAM`` names the device and inode of stderr) each line starts with
its syslog priority, ``<4>`` for a warning (sd-daemon(3)), so that ``journalctl -p warning``
finds the warnings; journald adds the time stamp. When python-systemd is installed its
``JournalHandler`` is used instead (native protocol, the priority as a field). The message
text stays the structured ``event key=value ...`` line either way.
"""

from __future__ import annotations

import logging
import os
import sys
from typing import TextIO

__all__ = [
    "PLAIN_FORMAT",
    "SYSLOG_PRIORITY",
    "JournalPrefixFormatter",
    "configure_logging",
    "journal_stream_is_stderr",
]

PLAIN_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"
#: logging level -> syslog priority (sd-daemon(3): <3> error, <4> warning, <6> info, <7> debug)
SYSLOG_PRIORITY = {
    logging.CRITICAL: 2,
    logging.ERROR: 3,
    logging.WARNING: 4,
    logging.INFO: 6,
    logging.DEBUG: 7,
}
#: Marks the handler this module installed, so that a second call replaces it.
_OWN = "_vtms_ecu_handler"


def _priority(levelno: int) -> int:
    for level in sorted(SYSLOG_PRIORITY, reverse=True):
        if levelno >= level:
            return SYSLOG_PRIORITY[level]
    return SYSLOG_PRIORITY[logging.DEBUG]


class JournalPrefixFormatter(logging.Formatter):
    """``<N>logger: message``; every line of a multi-line record (a traceback) gets the prefix,
    since journald stores each line as an entry of its own."""

    def __init__(self) -> None:
        super().__init__("%(name)s: %(message)s")

    def format(self, record: logging.LogRecord) -> str:
        prefix = f"<{_priority(record.levelno)}>"
        return "\n".join(prefix + line for line in super().format(record).splitlines())


def journal_stream_is_stderr(stream: TextIO | None = None) -> bool:
    """True when ``JOURNAL_STREAM`` (``device:inode``) is the file ``stream`` (stderr) writes to.

    systemd sets it for services whose stdout/stderr go to the journal; comparing it with the
    stream itself tells a redirected stderr (``2>file`` in a wrapper script) from the journal.
    """
    value = os.environ.get("JOURNAL_STREAM", "")
    device, _, inode = value.partition(":")
    if not (device.isdigit() and inode.isdigit()):
        return False
    try:
        st = os.fstat((stream or sys.stderr).fileno())
    except (OSError, ValueError, AttributeError):
        return False
    return st.st_dev == int(device) and st.st_ino == int(inode)


def _journal_handler() -> logging.Handler | None:
    try:
        from systemd.journal import JournalHandler  # type: ignore[import-not-found]
    except ImportError:
        return None
    return JournalHandler(SYSLOG_IDENTIFIER="vtms-ecu")  # type: ignore[no-any-return]


def configure_logging(level: str, stream: TextIO | None = None) -> logging.Handler | None:
    """Set the root level to ``level`` and install the one handler of this module.

    The handler goes in when the root has none but ours (as ``logging.basicConfig``): a host
    that set up logging itself (a test runner, an embedding program) keeps its handlers, and
    the level is honoured all the same. Returns the handler installed, if any.
    """
    root = logging.getLogger()
    root.setLevel(level.upper())
    for handler in list(root.handlers):
        if getattr(handler, _OWN, False):
            root.removeHandler(handler)
            handler.close()
    if root.handlers:
        return None
    out = stream or sys.stderr
    journal = journal_stream_is_stderr(out)
    handler = _journal_handler() if journal else None
    if handler is None:
        handler = logging.StreamHandler(out)
        formatter = JournalPrefixFormatter() if journal else logging.Formatter(PLAIN_FORMAT)
        handler.setFormatter(formatter)
    setattr(handler, _OWN, True)
    root.addHandler(handler)
    return handler
