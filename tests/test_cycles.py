"""Speed traces: packaged legal cycles, constant speed, user CSV files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vtms_ecu.cycles import (
    CONSTANT_ACCELERATION_M_S2,
    available_cycles,
    load_cycle,
)
from vtms_ecu.errors import ConfigError, DataError

KMH = 1.0 / 3.6


def distance_km(t: np.ndarray, v: np.ndarray) -> float:
    return float(np.trapezoid(v, t)) / 1e3


@pytest.mark.parametrize(
    ("spec", "duration_s", "km"),
    [
        ("nedc", 1180.0, 11.0),  # 11.013 km nominal
        ("wltc", 1800.0, 23.27),  # 23.266 km nominal (class 3b)
        ("NEDC", 1180.0, 11.0),
        (" wltc ", 1800.0, 23.27),
    ],
)
def test_legal_cycles(spec: str, duration_s: float, km: float) -> None:
    t, v = load_cycle(spec)
    assert t[0] == 0.0 and t[-1] == duration_s
    assert np.all(np.diff(t) == 1.0)  # 1 Hz
    assert t.shape == v.shape
    assert v[0] == 0.0 and v[-1] == 0.0  # rest to rest
    assert distance_km(t, v) == pytest.approx(km, rel=0.01)


def test_nedc_timing_follows_the_regulation() -> None:
    t, v = load_cycle("nedc")
    # urban part: idle 0..11 s, 15 km/h reached at 15 s and held to 23 s
    assert np.all(v[t <= 11] == 0.0)
    assert v[t == 15] == pytest.approx(15 * KMH)
    assert np.all(v[(t >= 15) & (t <= 23)] == pytest.approx(15 * KMH))
    # extra-urban part starts moving at 800 s, 120 km/h at 1120 s
    assert v[t == 800] == 0.0 and v[t == 801] > 0.0
    assert v[t == 1120] == pytest.approx(120 * KMH)
    assert v.max() == pytest.approx(120 * KMH)


def test_wltc_top_speed() -> None:
    _, v = load_cycle("wltc")
    assert v.max() == pytest.approx(131.3 * KMH)


def test_available_cycles() -> None:
    cycles = available_cycles()
    assert set(cycles) == {"nedc", "wltc"}
    for name in cycles:
        load_cycle(name)


def test_constant_speed() -> None:
    t, v = load_cycle("constant:120:3600")
    assert t[0] == 0.0 and t[-1] == 3600.0
    assert v[0] == 0.0
    assert np.all(np.diff(v) >= 0.0)
    ramp_s = 120 * KMH / CONSTANT_ACCELERATION_M_S2
    assert np.all(v[t >= ramp_s] == pytest.approx(120 * KMH))
    assert np.all(np.diff(v) / np.diff(t) <= CONSTANT_ACCELERATION_M_S2 + 1e-12)
    # the ramp costs half its duration at the target speed
    assert distance_km(t, v) == pytest.approx(120 * (3600 - ramp_s / 2) / 3600, rel=1e-3)


def test_constant_fractional_seconds_and_zero_speed() -> None:
    t, v = load_cycle("constant:0:10.5")
    assert t[-1] == 10.5 and np.all(v == 0.0)


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("constant:120", "expected constant:KMH:SECONDS"),
        ("constant:fast:60", "must be numbers"),
        ("constant:-10:60", "KMH must lie"),
        ("constant:nan:60", "KMH must lie"),
        ("constant:120:20", "longer than the 33 s ramp-up"),
        ("constant:0:0", "SECONDS must be >= 1"),
        ("constant:50:inf", "SECONDS must be"),
    ],
)
def test_constant_errors(spec: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_cycle(spec)


@pytest.mark.parametrize("spec", ["nedcc", "", "no/such/file.csv", "ftp75"])
def test_unknown_spec_lists_accepted_forms(spec: str) -> None:
    with pytest.raises(ConfigError) as excinfo:
        load_cycle(spec)
    text = str(excinfo.value)
    for form in ("nedc", "wltc", "constant:KMH:SECONDS", "time_s,vehicle_speed_kmh"):
        assert form in text


# --- CSV -------------------------------------------------------------------------------------


def write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "trace.csv"
    path.write_text(text, encoding="utf-8")
    return path


def test_csv_roundtrip_of_nedc(tmp_path: Path) -> None:
    t, v = load_cycle("nedc")
    rows = "".join(f"{a:g},{b * 3.6:.17g},x\n" for a, b in zip(t, v, strict=True))
    path = write(tmp_path, "time_s,vehicle_speed_kmh,comment\n" + rows)
    t2, v2 = load_cycle(str(path))
    np.testing.assert_array_equal(t2, t)
    np.testing.assert_allclose(v2, v, rtol=1e-12, atol=1e-12)


def test_csv_column_order_and_spaces(tmp_path: Path) -> None:
    path = write(tmp_path, "vehicle_speed_kmh, time_s\n0,0\n36, 1.5\n")
    t, v = load_cycle(str(path))
    np.testing.assert_array_equal(t, [0.0, 1.5])
    np.testing.assert_allclose(v, [0.0, 10.0])


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "empty file"),
        ("time_s,vehicle_speed_kmh\n", "at least 2 data rows, got 0"),
        ("time_s,vehicle_speed_kmh\n0,0\n", "at least 2 data rows, got 1"),
        ("time_s,speed_kmh\n0,0\n1,1\n", "missing column 'vehicle_speed_kmh'"),
        ("t,vehicle_speed_kmh\n0,0\n1,1\n", "missing column 'time_s'"),
        ("0,0\n1,1\n2,2\n", "missing column 'time_s'"),  # no header
        ("time_s,vehicle_speed_kmh\n0,0\n2,1\n1,2\n", r":4: time_s 1 s is not after"),
        ("time_s,vehicle_speed_kmh\n0,0\n0,1\n", "time must increase strictly"),
        ("time_s,vehicle_speed_kmh\n0,0\n1,nan\n", r":3: vehicle_speed_kmh is 'nan'"),
        ("time_s,vehicle_speed_kmh\n0,0\nNaN,1\n", r":3: time_s is 'NaN'"),
        ("time_s,vehicle_speed_kmh\n0,0\n1,-3\n", r":3: vehicle_speed_kmh -3 is negative"),
        ("time_s,vehicle_speed_kmh\n0,0\n1,fast\n", "'fast' is not a number"),
        ("time_s,vehicle_speed_kmh\n0,0\n1\n", r":3: vehicle_speed_kmh is empty"),
        ("time_s,vehicle_speed_kmh\n0,0\n1,\n", r":3: vehicle_speed_kmh is empty"),
    ],
)
def test_csv_errors(tmp_path: Path, text: str, match: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(DataError, match=match) as excinfo:
        load_cycle(str(path))
    assert str(path) in str(excinfo.value)


def test_csv_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "trace.csv"
    path.write_bytes(b"time_s,vehicle_speed_kmh\n0,0\n1,\xff\n")
    with pytest.raises(DataError, match="cannot read"):
        load_cycle(str(path))
