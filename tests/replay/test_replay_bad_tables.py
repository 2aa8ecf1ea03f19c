"""Malformed tables for import and calibration: a one-line error or a counted, reported
repair, never a traceback or a silent change (issue 23, 3)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vtms_ecu.calibration.data import recording_from_frame
from vtms_ecu.cli.main import main
from vtms_ecu.errors import DataError
from vtms_ecu.recordings import ReadStats, read_frames, read_recording, table_frames

BAD = Path(__file__).resolve().parents[1] / "data" / "bad_input"
ROWS = 20  # each crafted table has 20 rows, one (or half) of them bad


@pytest.mark.parametrize(
    ("name", "repair"),
    [
        ("table_time_inf.csv", "time_s: 1 row(s) not finite dropped"),  # was: OverflowError
        ("table_time_1e308.csv", "time_s: 1 row(s) with one bad time (leap) dropped"),
        ("table_time_1e7.csv", "time_s: 1 row(s) with one bad time (leap) dropped"),  # 3.7 GiB
        ("table_time_backwards.csv", "time_s: 1 row(s) with one bad time (backwards) dropped"),
        ("table_rpm_negative.csv", "engine_speed_rpm: 1 value(s) outside [0, 12000] dropped"),
        ("table_rpm_1e308.csv", "engine_speed_rpm: 1 value(s) outside [0, 12000] dropped"),
        ("table_coolant_1000.csv", "coolant_engine_out_degC: 1 value(s) outside [-50, 150]"),
    ],
)
def test_a_bad_row_is_dropped_and_reported(name, repair, db):
    df = read_recording(BAD / name, "generic")
    # A bad time drops its row; a bad value only the value (held from the row before, as
    # the presets hold sparse rows).
    assert len(df) == (ROWS - 1 if repair.startswith("time_s") else ROWS)
    assert any(repair in line for line in df.attrs["repairs"]), df.attrs["repairs"]
    assert np.all(np.diff(df["time_s"]) > 0) and df["time_s"].max() == 19.0
    assert df["engine_speed_rpm"].between(0, 12000).all()
    frames = table_frames(df, db)  # bounded by the rows: 19 s of frames
    assert len(frames) == pytest.approx(19 * (50 + 10 + 10), abs=5)


@pytest.mark.parametrize(
    ("name", "message"),
    [
        ("table_time_reset.csv", r"goes back from 9 s to 0 s at data row 11 .*clock reset"),
        ("table_one_timestamp.csv", "fewer than two distinct times"),  # was: exit 0, 1 row
    ],
)
def test_what_cannot_be_repaired_is_one_error_line(name, message):
    with pytest.raises(DataError, match=message):
        read_recording(BAD / name, "generic")


def test_import_cli_reports_the_repair_and_the_error(tmp_path, capsys):
    out = tmp_path / "x.log"
    assert (
        main(
            [
                "import",
                str(BAD / "table_rpm_negative.csv"),
                "--preset",
                "generic",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    err = capsys.readouterr().err
    assert "warning:" in err and "engine_speed_rpm: 1 value(s) outside" in err
    assert len(list(read_frames([out], stats=ReadStats()))) > 0
    assert (
        main(
            [
                "import",
                str(BAD / "table_one_timestamp.csv"),
                "--preset",
                "generic",
                "--out",
                str(out),
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert err.startswith("error: ") and len(err.strip().splitlines()) == 1
    assert "Traceback" not in err


def test_a_clean_table_is_not_changed(db):
    df = read_recording(BAD / "table_rpm_negative.csv", "generic")
    again = recording_from_frame(df.assign(coolant_radiator_out_degC=50.0), "again")
    assert len(again.trace.time_s) == len(df)  # checked twice: nothing more repaired


def test_calibration_channels_are_checked_too():
    df = read_recording(BAD / "table_rpm_negative.csv", "generic")
    df["oil_temp_degC"] = 90.0
    df.loc[3, "oil_temp_degC"] = np.inf  # was: scipy's "Residuals are not finite"
    df.loc[5, "coolant_engine_out_degC"] = 1000.0  # was: 8 parameters at their bounds
    rec = recording_from_frame(df, "trip")
    assert np.isnan(rec.measured_K["oil_temp_degC"][3])  # missing, not inf
    assert np.isnan(rec.measured_K["coolant_engine_out_degC"][5])
    assert np.isfinite(np.delete(rec.measured_K["oil_temp_degC"], 3)).all()


def test_table_frames_refuses_values_outside_the_dbc(db):
    df = read_recording(BAD / "table_rpm_negative.csv", "generic")
    df.loc[2, "vehicle_speed_kmh"] = 900.0  # an unchecked table: no silent clipping
    with pytest.raises(DataError, match=r"vehicle_speed_kmh: \d+ outside the DBC range 0..400"):
        table_frames(df, db)


def test_no_frames_are_made_inside_a_logging_gap(db):
    df = read_recording(BAD / "table_rpm_negative.csv", "generic")
    df.loc[df.index[-5:], "time_s"] += 1e7  # a confirmed gap of 116 days before the last rows
    frames = table_frames(df, db)
    assert len(frames) < 20 * 70  # was: 5e8 frames (3.7 GiB)
    t = np.array([f.t_ns for f in frames]) / 1e9
    assert not ((t > 15.0) & (t < 1e7)).any()
