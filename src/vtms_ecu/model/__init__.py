"""The thermal model: a reduced lumped-parameter network of the engine, pure numpy.

Public API (docs/api.md):

* :class:`Model` with :meth:`Model.step` (state in, state out, any dt), its :class:`Inputs`
  (SI boundary signals), :class:`State` and :class:`StepInfo`;
* :class:`ThermalParams` (what a vehicle file holds) and :data:`NODES` (node names, in order);
* :class:`Trace` (boundary signals over time), :class:`SimResult`, :func:`summarize`; the run
  itself is ``vtms_ecu.model.simulate.simulate`` (a submodule's name is never re-used here);
* :func:`drive` (a speed trace through the driver and driveline model) -> :class:`DriveTrace`;
* :class:`Observer` (state correction from the coolant sensor) and :class:`ObserverParams`;
* :class:`CoolDown` (the exact cool-down after key-off);
* :data:`EFFECTS` (the effect library by name) and :class:`Effect`.

The names are imported on first use (a submodule import stays as cheap as it was).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .cooldown import CoolDown
    from .driver import DriveTrace, drive
    from .effects import EFFECTS, Effect
    from .network import Inputs, Model, State, StepInfo
    from .observer import Observer, ObserverParams
    from .params import NODES, ThermalParams
    from .simulate import Result as SimResult
    from .simulate import Trace, summarize

__all__ = [
    "EFFECTS",
    "NODES",
    "CoolDown",
    "DriveTrace",
    "Effect",
    "Inputs",
    "Model",
    "Observer",
    "ObserverParams",
    "SimResult",
    "State",
    "StepInfo",
    "ThermalParams",
    "Trace",
    "drive",
    "summarize",
]

# Public name -> (submodule, name there)
_LAZY: dict[str, tuple[str, str]] = {
    "CoolDown": ("cooldown", "CoolDown"),
    "DriveTrace": ("driver", "DriveTrace"),
    "drive": ("driver", "drive"),
    "EFFECTS": ("effects", "EFFECTS"),
    "Effect": ("effects", "Effect"),
    "Inputs": ("network", "Inputs"),
    "Model": ("network", "Model"),
    "State": ("network", "State"),
    "StepInfo": ("network", "StepInfo"),
    "Observer": ("observer", "Observer"),
    "ObserverParams": ("observer", "ObserverParams"),
    "NODES": ("params", "NODES"),
    "ThermalParams": ("params", "ThermalParams"),
    "SimResult": ("simulate", "Result"),
    "Trace": ("simulate", "Trace"),
    "summarize": ("simulate", "summarize"),
}


def __getattr__(name: str) -> object:
    entry = _LAZY.get(name)
    if entry is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{entry[0]}"), entry[1])
    globals()[name] = value
    return value
