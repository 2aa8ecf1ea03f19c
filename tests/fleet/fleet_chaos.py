"""Tasks that kill the worker process running them, for the failure tests.

Imported by name on the workers ("fleet_chaos:kill_once"): spawned worker processes inherit the
test process's sys.path, which holds this folder. The tag `chaos_dir` says where to remember
what happened; `chaos=once` kills on the first attempt only, `chaos=always` on every attempt.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path

from vtms_ecu.fleet.tasks import model_task


def kill_worker(spec):  # type: ignore[no-untyped-def]
    tags = dict(spec.tags)
    mode = tags.get("chaos", "")
    if mode:
        marker = Path(tags["chaos_dir"]) / f"{spec.id}.attempts"
        attempts = int(marker.read_text()) if marker.exists() else 0
        marker.write_text(str(attempts + 1))
        if mode == "always" or (mode == "once" and attempts == 0):
            os.kill(os.getpid(), signal.SIGKILL)
    return model_task(spec)
