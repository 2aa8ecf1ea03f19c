"""Shared fixtures: the measured recordings beside the checkout, when they are there."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """../shared/data beside the checkout, or VTMS_DATA_DIR."""
    return Path(os.environ.get("VTMS_DATA_DIR", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    path = shared_data_dir()
    if not path.is_dir():
        pytest.skip(f"measured recordings not found at {path} (set VTMS_DATA_DIR)")
    return path
