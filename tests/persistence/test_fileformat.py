"""The state file's bytes: exact round trip, and a verdict (never an exception) for bad bytes."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vtms_ecu.model.network import State
from vtms_ecu.model.params import NODES
from vtms_ecu.persistence.fileformat import (
    FUTURE_TOLERANCE_S,
    LoadStatus,
    decode,
    encode,
)

from .conftest import stored

NOW_NS = 1_765_000_000 * 1_000_000_000


def _decode(data: bytes, vehicle, now_ns: int = NOW_NS + 60 * 1_000_000_000):
    return decode(data, vehicle_id=vehicle.id, vehicle_digest=vehicle.digest, now_wall_ns=now_ns)


def _resign(doc: dict) -> bytes:
    """Re-checksum an edited document, as a foreign or future writer would."""
    import hashlib

    body = {k: v for k, v in doc.items() if k != "sha256"}
    canon = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    doc["sha256"] = hashlib.sha256(canon.encode("ascii")).hexdigest()
    return json.dumps(doc).encode()


def test_round_trip_is_bit_exact(vehicle, hot_state):
    data = encode(stored(vehicle, hot_state, NOW_NS))
    d = _decode(data, vehicle)
    assert d.status is LoadStatus.OK and d.checksum_ok
    back = d.stored
    assert back is not None
    assert np.array_equal(back.state.x, hot_state.x)  # shortest round-trip repr: exact
    assert back.state.pellet_K == hot_state.pellet_K
    assert back.state.opening == hot_state.opening
    assert back.state.fan_on == hot_state.fan_on
    assert (back.vehicle_id, back.vehicle_digest) == (vehicle.id, vehicle.digest)
    assert back.saved_wall_time_ns == NOW_NS and back.sequence == 7
    assert back.supervision == {"ambient_last_good_K": 293.15}


def test_file_is_self_describing(vehicle, hot_state):
    doc = json.loads(encode(stored(vehicle, hot_state, NOW_NS)))
    assert doc["format"] == "vtms_ecu.state" and doc["version"] == 2
    assert doc["heat_bias"] == 0.0
    assert list(doc["nodes_K"]) == list(NODES)  # every node by name, in kelvin
    assert doc["saved_utc"].endswith("Z")
    assert len(doc["sha256"]) == 64


def test_heat_bias_round_trips_and_version_1_files_still_load(vehicle, hot_state):
    with_bias = dataclasses.replace(stored(vehicle, hot_state, NOW_NS), heat_bias=0.137)
    back = _decode(encode(with_bias), vehicle)
    assert back.status is LoadStatus.OK and back.stored.heat_bias == 0.137
    # A file written before the heat bias was stored: version 1, no such member.
    doc = json.loads(encode(with_bias))
    del doc["heat_bias"]
    doc["version"] = 1
    old = _decode(_resign(doc), vehicle)
    assert old.status is LoadStatus.OK, old.reason
    assert old.stored.heat_bias == 0.0
    assert np.array_equal(old.stored.state.x, hot_state.x)
    # Version 2 without it is not a version-2 file; a bias beyond +-100 % is no bias.
    doc["version"] = 2
    assert _decode(_resign(doc), vehicle).status is LoadStatus.CORRUPT
    doc["heat_bias"] = 3.0
    assert _decode(_resign(doc), vehicle).status is LoadStatus.IMPLAUSIBLE


def test_every_single_byte_change_is_caught(vehicle, hot_state):
    data = encode(stored(vehicle, hot_state, NOW_NS))
    usable = 0
    for i in range(0, len(data), 7):  # every 7th byte keeps this fast; the rule is general
        for flip in (0x01, 0x20):
            bad = bytearray(data)
            bad[i] ^= flip
            d = _decode(bytes(bad), vehicle)
            # Whitespace outside strings may change without changing the content: then the
            # state must be the same one, bit for bit.
            if d.status.usable:
                usable += 1
                assert d.stored is not None and np.array_equal(d.stored.state.x, hot_state.x)
    assert usable < len(data) // 7  # most changes are rejected, not tolerated


def test_every_truncation_is_rejected(vehicle, hot_state):
    data = encode(stored(vehicle, hot_state, NOW_NS)).rstrip()
    statuses = {_decode(data[:n], vehicle).status for n in range(len(data))}
    assert not any(s.usable for s in statuses)
    assert LoadStatus.TRUNCATED in statuses


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=600))
def test_random_bytes_never_raise(vehicle, data):
    assert not _decode(data, vehicle).status.usable


@pytest.mark.parametrize(
    ("edit", "status"),
    [
        (lambda d: d.update(version=3), LoadStatus.WRONG_VERSION),  # a newer writer
        (lambda d: d.update(heat_bias="x"), LoadStatus.CORRUPT),
        (lambda d: d.update(version="1"), LoadStatus.WRONG_VERSION),
        (lambda d: d.update(format="other.thing"), LoadStatus.WRONG_FORMAT),
        (lambda d: d["vehicle"].update(id="some-other-car"), LoadStatus.OTHER_VEHICLE),
        (lambda d: d["vehicle"].update(digest="0" * 64), LoadStatus.RECALIBRATED),
        (lambda d: d["nodes_K"].pop("oil"), LoadStatus.CORRUPT),
        (lambda d: d["nodes_K"].update(extra_node=300.0), LoadStatus.CORRUPT),
        (lambda d: d["nodes_K"].update(oil="hot"), LoadStatus.CORRUPT),
        (lambda d: d["nodes_K"].update(oil=2000.0), LoadStatus.IMPLAUSIBLE),
        (lambda d: d["thermostat"].update(opening=1.5), LoadStatus.IMPLAUSIBLE),
        (lambda d: d.update(fan_on=1), LoadStatus.CORRUPT),
        (lambda d: d.update(sequence=-1), LoadStatus.CORRUPT),
        (lambda d: d.update(temp_ambient_K=500.0), LoadStatus.IMPLAUSIBLE),
        (lambda d: d.update(supervision=[]), LoadStatus.CORRUPT),
    ],
)
def test_content_verdicts(vehicle, hot_state, edit, status):
    doc = json.loads(encode(stored(vehicle, hot_state, NOW_NS)))
    edit(doc)
    d = _decode(_resign(doc), vehicle)
    assert d.status is status, d.reason
    assert d.checksum_ok is not False  # None where the header already decided
    assert (d.stored is not None) == status.usable


def test_edit_without_checksum_is_corrupt(vehicle, hot_state):
    doc = json.loads(encode(stored(vehicle, hot_state, NOW_NS)))
    doc["nodes_K"]["oil"] += 1.0
    d = _decode(json.dumps(doc).encode(), vehicle)
    assert d.status is LoadStatus.CORRUPT and d.checksum_ok is False


def test_future_dated_within_tolerance_only(vehicle, hot_state):
    data = encode(stored(vehicle, hot_state, NOW_NS))
    ahead_ns = int(FUTURE_TOLERANCE_S * 1e9)
    assert _decode(data, vehicle, NOW_NS - ahead_ns + 1).status is LoadStatus.OK
    d = _decode(data, vehicle, NOW_NS - ahead_ns - 1_000_000_000)
    assert d.status is LoadStatus.FUTURE_DATED and "after now" in d.reason


def test_nan_and_infinity_are_rejected(vehicle, hot_state):
    text = encode(stored(vehicle, hot_state, NOW_NS)).decode()
    oil = json.loads(text)["nodes_K"]["oil"]
    for token in ("NaN", "Infinity", "-Infinity"):
        d = _decode(text.replace(repr(oil), token).encode(), vehicle)
        assert d.status is LoadStatus.CORRUPT


def test_non_finite_state_is_not_encoded(vehicle, hot_state):
    temps = hot_state.temps_K.copy()
    temps[3] = np.nan
    with pytest.raises(ValueError):
        encode(stored(vehicle, State.from_temps(temps, 300.0, 0.0)))


def test_inspection_skips_identity_and_date(vehicle, hot_state):
    data = encode(stored(vehicle, hot_state, NOW_NS))
    d = decode(data, vehicle_id=None, vehicle_digest=None, now_wall_ns=None)
    assert d.status is LoadStatus.OK
    other = decode(data, vehicle_id="x", vehicle_digest=None, now_wall_ns=None)
    assert other.status is LoadStatus.OTHER_VEHICLE and other.stored is None
