"""Replay from a stored state: the model starts from a state file instead of a cold start.

Replay runs on log time, not wall time, so no cool-down over a soak is applied and the file's
date is not checked; the vehicle must match (a state of another vehicle is a StateFileError).
"""

from __future__ import annotations

from pathlib import Path

from vtms_ecu.errors import StateFileError
from vtms_ecu.persistence.store import read_state
from vtms_ecu.service.core import ServiceCore

__all__ = ["restore_from_file"]


def restore_from_file(core: ServiceCore, path: str | Path) -> None:
    """Restore ``core``'s model state from the state file; StateFileError if unusable."""
    p = Path(path)
    decoded = read_state(
        p, vehicle_id=core.vehicle.id, vehicle_digest=core.vehicle.digest, now_wall_ns=None
    )
    if not decoded.status.usable or decoded.stored is None:
        raise StateFileError(f"state file {p}: {decoded.status.value} ({decoded.reason})")
    core.restore(decoded.stored.state)
