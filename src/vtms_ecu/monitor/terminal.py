"""The live view on a terminal (plain ANSI), or plain lines where there is none.

The live view owns the screen while it runs: the alternate screen (the shell's screen comes
back at the end), the cursor hidden, every frame repainted from the top-left corner with each
line cleared to its end and the rest of the screen cleared below, at the size the terminal has
at that moment. So nothing of an earlier frame can stay behind, whatever the size or a resize,
and a stray write to the terminal is gone at the next frame. The log, which would print into
the view, goes into the view's last lines while it runs (and is written to stderr again at the
end); when stderr is not the terminal (``2>file``) the log goes there untouched.
"""

from __future__ import annotations

import collections
import logging
import os
import shutil
import sys
from collections.abc import Sequence
from typing import TextIO

__all__ = ["LiveScreen", "PlainLines", "is_terminal"]

_ENTER = "\x1b[?1049h\x1b[?25l"  # alternate screen, cursor hidden
_LEAVE = "\x1b[?25h\x1b[?1049l"
_HOME = "\x1b[H"
_EOL = "\x1b[K"  # clear to the end of the line
_EOS = "\x1b[J"  # clear to the end of the screen
#: Log records kept for the view (the last ones that fit are shown).
_LOG_KEEP = 200


def is_terminal(stream: TextIO) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


def _same_terminal(a: TextIO, b: TextIO) -> bool:
    try:
        return is_terminal(b) and os.path.samestat(os.fstat(a.fileno()), os.fstat(b.fileno()))
    except (OSError, ValueError, AttributeError):
        return False


class _Capture(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.records: collections.deque[logging.LogRecord] = collections.deque(maxlen=_LOG_KEEP)

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


class LiveScreen:
    """``with LiveScreen() as view: view.draw(lines_for(width, height))``."""

    def __init__(self, out: TextIO | None = None, err: TextIO | None = None) -> None:
        self.out = out or sys.stdout
        self.err = err or sys.stderr
        self._capture: _Capture | None = None
        self._moved: list[logging.Handler] = []

    def size(self) -> tuple[int, int]:
        """(columns, lines) of the terminal now."""
        size = shutil.get_terminal_size((80, 24))
        return max(size.columns, 20), max(size.lines, 3)

    def log_lines(self) -> list[str]:
        if self._capture is None:
            return []
        fmt = logging.Formatter("%(levelname)s %(name)s: %(message)s")
        return [" " + fmt.format(r).replace("\n", " | ") for r in self._capture.records]

    def __enter__(self) -> LiveScreen:
        root = logging.getLogger()
        # Handlers that write to this terminal would print into the view: park them.
        for handler in list(root.handlers):
            stream = getattr(handler, "stream", None)
            if stream is not None and _same_terminal(self.out, stream):
                root.removeHandler(handler)
                self._moved.append(handler)
        if self._moved:
            self._capture = _Capture()
            self._capture.setLevel(min(h.level for h in self._moved))
            root.addHandler(self._capture)
        self.out.write(_ENTER)
        self.out.flush()
        return self

    def draw(self, lines: Sequence[str]) -> None:
        text = _HOME + "".join(line + _EOL + "\r\n" for line in lines[:-1])
        if lines:
            text += lines[-1] + _EOL
        self.out.write(text + _EOS)
        self.out.flush()

    def __exit__(self, *exc: object) -> None:
        self.out.write(_LEAVE)
        self.out.flush()
        root = logging.getLogger()
        if self._capture is not None:
            root.removeHandler(self._capture)
        for handler in self._moved:
            root.addHandler(handler)
            if self._capture is not None:
                for record in self._capture.records:
                    if record.levelno >= handler.level:
                        handler.handle(record)
        self._moved.clear()
        self._capture = None


class PlainLines:
    """No terminal: one line each time :meth:`line` is called (the caller decides how often)."""

    def __init__(self, out: TextIO | None = None) -> None:
        self.out = out or sys.stdout

    def line(self, text: str) -> None:
        self.out.write(text + "\n")
        self.out.flush()
