"""Fuzzing the table presets, the state loader and the vehicle-file loader: a one-line error of
the project's own tree or a result that passed every check, never another exception."""

from __future__ import annotations

import copy
import hashlib
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from fuzz_profile import fuzz
from hypothesis import given
from hypothesis import strategies as st

from vtms_ecu.errors import ConfigError, DataError
from vtms_ecu.model.network import State
from vtms_ecu.persistence.fileformat import StoredState, decode, encode
from vtms_ecu.recordings import PHYSICAL_RANGES, read_recording, table_frames
from vtms_ecu.vehicle import load_vehicle, reference_vehicle_path, vehicle_from_mapping

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

NUMBERS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-300, -3000.0, 1e7, 1e308, 1000.0, 5.0]),
    st.integers(-(10**20), 10**20),
)
CELL = st.one_of(NUMBERS.map(repr), st.sampled_from(["", "nan", "inf", "x", "1,5", " 3 "]))


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle()


@pytest.fixture(scope="module")
def db():
    from vtms_ecu.canio.dbc import load_database

    return load_database()


def _times(draw: st.DrawFn, n: int) -> list[str]:
    base = np.cumsum(draw(st.lists(st.floats(0, 40), min_size=n, max_size=n)))
    cells = [repr(float(t)) for t in base]
    for _ in range(draw(st.integers(0, 3))):  # a few bad times
        cells[draw(st.integers(0, n - 1))] = draw(CELL)
    return cells


@st.composite
def generic_table(draw: st.DrawFn) -> str:
    n = draw(st.integers(1, 25))
    columns = ["time_s", "engine_speed_rpm", "bmep_bar", "vehicle_speed_kmh", "ambient_temp_degC"]
    columns += draw(
        st.lists(
            st.sampled_from(["coolant_engine_out_degC", "engine_running", "fan_duty_pct"]),
            unique=True,
        )
    )
    rows = [_times(draw, n)]
    for _ in columns[1:]:
        good = draw(st.floats(0, 100))
        cells = [repr(good)] * n
        for _ in range(draw(st.integers(0, 3))):
            cells[draw(st.integers(0, n - 1))] = draw(CELL)
        rows.append(cells)
    return ",".join(columns) + "\n" + "".join(",".join(r) + "\n" for r in zip(*rows, strict=True))


def _check_table(text: str, preset: str, vehicle, db) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "t.csv"
        path.write_text(text)
        try:
            df = read_recording(path, preset, vehicle)
        except DataError as exc:
            assert "\n" not in str(exc)
            return
    t = df["time_s"].to_numpy(float)
    assert np.isfinite(t).all() and (np.diff(t) > 0).all() and len(t) >= 2
    for column, (lo, hi) in PHYSICAL_RANGES.items():
        if column in df.columns:
            values = df[column].to_numpy(float)
            values = values[~np.isnan(values)]  # NaN: missing (only optional columns)
            assert ((values >= lo) & (values <= hi)).all(), column
    try:
        table_frames(df, db)  # encodable, bounded
    except DataError as exc:  # e.g. an optional column left without any value
        assert "\n" not in str(exc)


@fuzz(40)
@given(text=generic_table())
def test_generic_tables(text, vehicle, db):
    _check_table(text, "generic", vehicle, db)


@st.composite
def carobd_table(draw: st.DrawFn) -> str:
    n = draw(st.integers(1, 20))
    header = (
        "ENGINE_RUN_TINE (),ENGINE_RPM (),VEHICLE_SPEED (),ENGINE_LOAD (),COOLANT_TEMPERATURE ()"
    )
    rows = [_times(draw, n)] + [[draw(CELL) for _ in range(n)] for _ in range(4)]
    return header + "\n" + "".join(",".join(r) + "\n" for r in zip(*rows, strict=True))


@fuzz(30)
@given(text=carobd_table())
def test_carobd_tables(text, vehicle, db):
    _check_table(text, "carobd", vehicle, db)


@st.composite
def kit_table(draw: st.DrawFn) -> str:
    n = draw(st.integers(1, 20))
    header = (
        "Time,Engine RPM,Vehicle speed,Air Flow Rate from Mass Flow Sensor,"
        "Ambient air temperature,Engine Coolant Temperature"
    )
    clock = [f"10:{i // 60:02d}:{i % 60:02d}.0" for i in range(n)]
    for _ in range(draw(st.integers(0, 2))):
        clock[draw(st.integers(0, n - 1))] = draw(st.sampled_from(["", "25:99:99", "x", "1:2:3"]))
    rows = [clock] + [[draw(CELL) for _ in range(n)] for _ in range(5)]
    return header + "\n" + "".join(",".join(r) + "\n" for r in zip(*rows, strict=True))


@fuzz(30)
@given(text=kit_table())
def test_kit_tables(text, vehicle, db):
    _check_table(text, "kit-seat-leon", vehicle, db)


# --- the state loader ------------------------------------------------------------------------
JSON = st.recursive(
    st.one_of(
        st.none(),
        st.booleans(),
        NUMBERS.filter(lambda x: not isinstance(x, float) or math.isfinite(x)),
        st.text(max_size=8),
    ),
    lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)
    ),
    max_leaves=8,
)


def _resigned(doc: dict) -> bytes:
    body = {k: v for k, v in doc.items() if k != "sha256"}
    try:
        canonical = json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    except (TypeError, ValueError):
        return json.dumps(doc, default=str).encode()
    doc = {**body, "sha256": hashlib.sha256(canonical.encode("ascii")).hexdigest()}
    return json.dumps(doc).encode()


@fuzz(50)
@given(data=st.data())
def test_state_documents_with_a_valid_checksum(data):
    doc = json.loads(encode(StoredState(State.uniform(330.0), "v", "d", 10**18, 3, 293.15, {})))
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(
            st.sampled_from(
                [
                    ("sequence",),
                    ("saved_wall_time_ns",),
                    ("nodes_K", "fire_deck"),
                    ("nodes_K", "oil"),
                    ("thermostat", "opening"),
                    ("thermostat",),
                    ("fan_on",),
                    ("temp_ambient_K",),
                    ("vehicle", "id"),
                    ("supervision",),
                    ("nodes_K",),
                    ("version",),
                    ("extra",),
                ]
            )
        )
        node = doc
        for key in path[:-1]:
            node = node[key] if isinstance(node.get(key), dict) else node.setdefault(key, {})
        node[path[-1]] = data.draw(JSON)
    d = decode(_resigned(doc), vehicle_id=None, vehicle_digest=None, now_wall_ns=None)
    if d.status.usable:
        assert d.stored is not None and np.isfinite(d.stored.state.temps_K).all()
    else:
        assert d.stored is None and d.reason


@fuzz(100)
@given(blob=st.binary(max_size=4096))
def test_state_bytes(blob):
    d = decode(blob, vehicle_id="v", vehicle_digest="d", now_wall_ns=10**18)
    assert not d.status.usable


# --- the vehicle-file loader -----------------------------------------------------------------
REFERENCE = tomllib.loads(reference_vehicle_path().read_text())


def _paths(node, prefix=()):
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list) and node and isinstance(node[0], dict):
        for i, v in enumerate(node):
            yield from _paths(v, (*prefix, i))
    else:
        yield prefix


LEAVES = list(_paths(REFERENCE))
VALUE = st.one_of(
    NUMBERS,
    st.text(max_size=6),
    st.booleans(),
    st.lists(NUMBERS, max_size=4),
    st.dictionaries(st.text(max_size=4), NUMBERS, max_size=2),
)


@fuzz(100)
@given(data=st.data())
def test_vehicle_files(data):
    mapping = copy.deepcopy(REFERENCE)
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(LEAVES))
        node = mapping
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = data.draw(VALUE)
    try:
        v = vehicle_from_mapping(mapping)
    except ConfigError as exc:
        assert "\n" not in str(exc)
        return
    assert all(c > 0 and math.isfinite(c) for c in v.thermal.capacity_J_per_K)
