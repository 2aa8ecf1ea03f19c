"""Keep the daemon's start-up lean: import python-can without its optional MF4 support.

python-can imports ``asammdf`` when it is installed (for MF4 logs), and asammdf imports pandas,
polars and more: about a second of start-up and tens of MB that the daemon never uses (it
must not import pandas). :func:`import_can_lean` imports python-can with asammdf hidden, then
un-hides it, so that code that imports asammdf itself later in the same process still can.
Call it before anything imports ``can`` or ``cantools``; later calls do nothing.
"""

from __future__ import annotations

import importlib
import sys

#: Optional python-can dependencies the daemon does not need.
HIDDEN_OPTIONAL_MODULES = ("asammdf",)


def import_can_lean() -> None:
    """Import ``can`` without the modules in HIDDEN_OPTIONAL_MODULES (no-op if imported)."""
    if "can" in sys.modules:
        return
    hidden = [name for name in HIDDEN_OPTIONAL_MODULES if name not in sys.modules]
    for name in hidden:
        sys.modules[name] = None  # type: ignore[assignment]  # makes `import name` fail
    try:
        importlib.import_module("can")
    finally:
        for name in hidden:
            if sys.modules.get(name, False) is None:
                del sys.modules[name]
