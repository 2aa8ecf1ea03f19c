"""The one small tree of errors raised before the real-time loop starts.

Inside the loop nothing raises out of a bad frame: it is counted and flagged instead.
"""

from __future__ import annotations


class VtmsError(Exception):
    """Base of every error vtms_ecu raises on purpose."""


class ConfigError(VtmsError):
    """A configuration or vehicle-file field is missing or wrong; the message names it."""


class DbcError(VtmsError):
    """The DBC file cannot be loaded or lacks a message or signal of the contract."""


class StateFileError(VtmsError):
    """A stored-state file is missing, corrupt, truncated, of another version or vehicle."""


class DataError(VtmsError):
    """A measured table or log is unusable (missing columns, no rows, unreadable)."""
