"""vtms_ecu: a virtual ECU publishing model-based engine temperatures on CAN.

The Python API: :mod:`vtms_ecu.model` (the thermal model), :mod:`vtms_ecu.replay` (CAN logs
through the service core) and :mod:`vtms_ecu.calibration` (fitting the model to measurements);
see docs/api.md. ``__version__`` comes from the installed package's metadata.
"""

from __future__ import annotations

__all__ = ["__version__"]


def __getattr__(name: str) -> str:
    # Read on first use: the package metadata is the version's only source (pyproject.toml).
    if name == "__version__":
        from importlib.metadata import PackageNotFoundError, version

        try:
            value = version("vtms-ecu")
        except PackageNotFoundError:  # a source tree on sys.path, not installed
            value = "0+unknown"
        globals()["__version__"] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
