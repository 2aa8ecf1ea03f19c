"""vtms_ecu: a virtual ECU publishing model-based engine temperatures on CAN."""

from __future__ import annotations

__version__ = "0.1.0"
