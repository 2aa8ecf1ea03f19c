"""Fixtures of the CAN boundary tests: the project's DBC and python-can virtual bus pairs."""

from __future__ import annotations

import itertools
from collections.abc import Iterator
from pathlib import Path

import can
import pytest
from cantools.database import Database

from vtms_ecu.canio.dbc import load_database

_REPO_DBC = Path(__file__).resolve().parents[2] / "dbc" / "vtms_ecu.dbc"
_channels = itertools.count()


@pytest.fixture(scope="session")
def db() -> Database:
    return load_database(_REPO_DBC)


@pytest.fixture
def bus_pair() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """A sender and a receiver on a private virtual channel (frames are delivered on send)."""
    channel = f"vtms-canio-{next(_channels)}"
    with (
        can.Bus(interface="virtual", channel=channel, preserve_timestamps=True) as tx,
        can.Bus(interface="virtual", channel=channel) as rx,
    ):
        yield tx, rx
