"""The live view in a real terminal: tmux runs it, capture-pane reads the screen.

``monitor_harness.py`` runs ``vtms-ecu monitor`` against the real daemon on a virtual channel and
meanwhile logs a warning, sends frames with a wrong CRC and writes stray text straight to the
terminal. At each terminal size the screen must hold the view once (no line of an earlier frame
left behind, nothing wrapped), the rejected frames by cause, the warning in the view's log
lines, and no stray text after the next redraw. The demo, which shows the same view, is run
the same way at the size where its old view left lines behind. Every pane starts at once (a
module fixture), so the tests wait for them side by side.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.skipif(shutil.which("tmux") is None, reason="needs tmux")

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
TEMPS = ("StagnantCoolantTemp", "ValveBridgeTemp", "CoolantTempEngineOutModel", "OilTempModel")
#: The harness's view runs this long; the waits below stay well inside it.
DURATION_S = 7.0
#: Bound for the view to show everything the harness does (start-up of Python included).
WAIT_S = 25.0


class Pane:
    """One tmux server of its own (-L), one window of the given size."""

    def __init__(self, name: str, width: int, height: int, command: str) -> None:
        self.server = f"vtms-test-{name}-{os.getpid()}"
        self.width, self.height = width, height
        env = {k: v for k, v in os.environ.items() if not k.startswith("TMUX")}
        self._run("new-session", "-d", "-s", "t", "-x", str(width), "-y", str(height), env=env)
        self._run("set-option", "-g", "remain-on-exit", "on")
        self._run("set-option", "-g", "window-size", "manual")
        self._run("respawn-pane", "-k", "-t", "t", command)

    def _run(self, *args: str, env: dict[str, str] | None = None) -> str:
        out = subprocess.run(
            ["tmux", "-L", self.server, *args], capture_output=True, text=True, env=env
        )
        assert out.returncode == 0, out.stderr
        return out.stdout

    def capture(self) -> list[str]:
        return self._run("capture-pane", "-p", "-t", "t").split("\n")[: self.height]

    def resize(self, width: int, height: int) -> None:
        self._run("resize-window", "-t", "t", "-x", str(width), "-y", str(height))
        self.width, self.height = width, height

    def wait_for(self, *texts: str) -> list[str]:
        deadline = time.monotonic() + WAIT_S
        while True:
            screen = self.capture()
            joined = "\n".join(screen)
            if all(t in joined for t in texts):
                return screen
            if time.monotonic() > deadline:
                raise AssertionError(f"{texts} never on the screen:\n{joined}")
            time.sleep(0.2)

    def close(self) -> None:
        subprocess.run(["tmux", "-L", self.server, "kill-server"], capture_output=True)


def harness_command(stderr_to: Path | None = None) -> str:
    redirect = f" 2>{stderr_to}" if stderr_to is not None else ""
    python = sys.executable
    return f"cd {REPO} && exec {python} {HERE / 'monitor_harness.py'} {DURATION_S}{redirect}"


SIZES = [(80, 24), (120, 40), (200, 60)]
DEMO = f"cd {REPO} && exec {sys.executable} -m vtms_ecu demo --speed 60 --duration 600"


@pytest.fixture(scope="module")
def panes(tmp_path_factory):
    log = tmp_path_factory.mktemp("monitor") / "stderr.log"
    started = {f"{w}x{h}": Pane(f"{w}x{h}", w, h, harness_command()) for w, h in SIZES}
    started["resize"] = Pane("resize", 120, 40, harness_command())
    started["stderr"] = Pane("stderr", 120, 40, harness_command(stderr_to=log))
    started["stderr"].log = log  # type: ignore[attr-defined]
    started["demo"] = Pane("demo", 120, 40, DEMO)
    yield started
    for pane in started.values():
        pane.close()


def assert_one_clean_view(screen: list[str], width: int, title: str) -> None:
    text = "\n".join(screen)
    assert sum(line.startswith(title) for line in screen) == 1, text
    assert screen[0].startswith(title), text
    for name in TEMPS:  # each temperature row exactly once: nothing of an older frame left
        assert sum(line.startswith(name) for line in screen) == 1, text
    assert all(len(line) <= width - 1 for line in screen), text  # nothing wrapped
    assert "STRAY" not in text, text


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_monitor_view_at_terminal_sizes(panes, size) -> None:
    width, _height = size
    pane = panes[f"{width}x{_height}"]
    pane.wait_for("wrong_crc 5", "harness_warning")
    time.sleep(1.0)  # the stray write comes 0.5 s after the bad frames; 5 redraws after it
    screen = pane.capture()
    assert_one_clean_view(screen, width, "vtms-ecu monitor")
    log_at = screen.index("log")
    assert any("WARNING harness: harness_warning" in line for line in screen[log_at:])
    assert any(line.startswith("  VirtualTemps ") and " ok " in line for line in screen)
    assert "mode Normal" in screen[0]


def test_monitor_view_survives_a_resize(panes) -> None:
    pane = panes["resize"]
    pane.wait_for("wrong_crc 5")
    pane.resize(80, 24)
    time.sleep(0.8)
    assert_one_clean_view(pane.capture(), 80, "vtms-ecu monitor")
    pane.resize(200, 60)
    time.sleep(0.8)
    assert_one_clean_view(pane.capture(), 200, "vtms-ecu monitor")


def test_monitor_with_the_log_on_stderr_elsewhere(panes) -> None:
    pane = panes["stderr"]
    pane.wait_for("wrong_crc 5")
    time.sleep(1.0)
    screen = pane.capture()
    assert_one_clean_view(screen, 120, "vtms-ecu monitor")
    assert "log" not in screen  # the log went to its file, not into the view
    text = pane.log.read_text()
    assert "WARNING harness: harness_warning while the view runs" in text
    assert "STRAY" in text  # the stray write went to the file too, as it should


def test_demo_view_leaves_no_lines_behind(panes) -> None:
    # The old view left the first two lines of every simulated minute behind at 120x40 and the
    # daemon's INFO lines printed into it. Two simulated minutes at x60: the once-a-minute
    # status line comes twice.
    pane = panes["demo"]
    for minute_line in ("rx_used=4200", "rx_used=8400"):
        screen = pane.wait_for(minute_line)
        assert_one_clean_view(screen, 120, "vtms-ecu demo")
        log_at = screen.index("log")
        assert not any(" INFO " in line for line in screen[:log_at])
        assert sum(line.startswith("t = ") for line in screen) == 1
