"""The optional parts of the install: which extra brings which module, and a clear error.

The core install is what the daemon imports (numpy, python-can, cantools, autosar-e2e) plus
what ``demo``, ``monitor``, ``doctor``, ``config``, ``state`` and ``vehicle`` need. The rest
comes with extras named after the roles (``pip install 'vtms-ecu[offline]'``). A command that
needs a missing one raises :class:`MissingExtraError`, which the CLI prints as one line.
"""

from __future__ import annotations

import importlib.util
import sys

from vtms_ecu.errors import ConfigError

__all__ = ["EXTRAS", "MissingExtraError", "extra_of", "missing_modules", "require"]

#: Extra -> the top-level modules it brings (what the code imports, not the package names).
EXTRAS: dict[str, tuple[str, ...]] = {
    "offline": ("pandas", "scipy", "matplotlib", "tqdm"),
    "parquet": ("pyarrow",),
    "fleet": ("distributed", "dask"),
    "mf4": ("asammdf",),
    "metrics": ("prometheus_client",),
    "secoc": ("cryptography",),
    "obd": ("isotp",),
}


class MissingExtraError(ConfigError):
    """A command needs a module of an extra that is not installed."""

    def __init__(self, extra: str, module: str, purpose: str) -> None:
        self.extra, self.module, self.purpose = extra, module, purpose
        super().__init__(
            f"{purpose} needs {module}, which is not installed: pip install 'vtms-ecu[{extra}]'"
        )


def extra_of(module: str) -> str | None:
    """The extra that brings the top-level module of ``module`` (None: not from an extra)."""
    top = module.split(".", 1)[0]
    for extra, modules in EXTRAS.items():
        if top in modules:
            return extra
    return None


def _importable(name: str) -> bool:
    if name in sys.modules:
        return sys.modules[name] is not None  # None: import blocked
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False


def missing_modules(extra: str) -> list[str]:
    """The modules of ``extra`` that cannot be imported here (found without importing them)."""
    return [name for name in EXTRAS[extra] if not _importable(name)]


def require(extra: str, purpose: str) -> None:
    """Raise MissingExtraError unless every module of ``extra`` can be imported.

    ``purpose`` says who asks, e.g. ``"vtms-ecu replay --out results.parquet"``.
    """
    missing = missing_modules(extra)
    if missing:
        raise MissingExtraError(extra, missing[0], purpose)
