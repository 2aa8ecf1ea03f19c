"""Import presets: messy measured tables -> the generic columns -> DBC frames in a CAN log."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from vtms_ecu.airflow import bmep_from_air_flow
from vtms_ecu.canio.codec import InputDecoder
from vtms_ecu.canio.dbc import load_database
from vtms_ecu.cli.main import main
from vtms_ecu.errors import DataError
from vtms_ecu.recordings import read_frames, read_recording, table_frames
from vtms_ecu.vehicle import load_vehicle


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle()


@pytest.fixture(scope="module")
def db():
    return load_database()


def _generic_csv(path: Path, n: int = 51, coolant: bool = True) -> Path:
    t = np.arange(n) * 1.0
    df = pd.DataFrame(
        {
            "time_s": t,
            "engine_speed_rpm": 800 + 20 * t,
            "bmep_bar": np.linspace(0, 10, n),
            "vehicle_speed_kmh": np.linspace(0, 50, n),
            "ambient_temp_degC": 20.0,
        }
    )
    if coolant:
        df["coolant_engine_out_degC"] = 20 + t
    df.to_csv(path, index=False)
    return path


def test_generic_round_trip_through_the_dbc(tmp_path, db):
    table = _generic_csv(tmp_path / "g.csv")
    df = read_recording(table, "generic")
    frames = table_frames(df, db)
    decoder = InputDecoder(db)
    by_msg: dict[str, list] = {}
    for f in frames:
        d = decoder.decode(f.arbitration_id, f.data, f.t_ns)
        assert d is not None and d.status.usable  # counters and CRCs are right
        by_msg.setdefault(d.message, []).append((f.t_ns, d.values))
    # Cycle times from the DBC: 20 ms and 100 ms over 50 s, both ends included.
    assert len(by_msg["EngineData"]) == 50 * 50 + 1
    assert len(by_msg["VehicleData"]) == len(by_msg["CoolantData"]) == 50 * 10 + 1
    t_ns, values = by_msg["EngineData"][1250]  # t = 25 s
    assert t_ns == 25_000_000_000
    # Linear interpolation between rows; tolerance: the DBC resolution (0.25 rpm, 0.01 bar).
    assert values["EngineSpeed"] == pytest.approx(1300.0, abs=0.25)
    assert values["BMEP"] == pytest.approx(5.0, abs=0.01)
    assert values["EngineRunning"] == 1
    _, coolant = by_msg["CoolantData"][250]
    assert coolant["CoolantTempEngineOut"] == pytest.approx(45.0, abs=0.1)
    assert coolant["CoolantPumpDuty"] == 127.5  # absent column: MechanicalPump
    assert coolant["FanDuty"] == 0


def test_no_coolant_column_sends_no_coolant_data(tmp_path, db):
    df = read_recording(_generic_csv(tmp_path / "g.csv", coolant=False), "generic")
    ids = {f.arbitration_id for f in table_frames(df, db)}
    assert db.get_message_by_name("CoolantData").frame_id not in ids


def test_missing_column_is_named(tmp_path):
    path = tmp_path / "bad.csv"
    pd.DataFrame({"time_s": [0, 1], "engine_speed_rpm": [800, 900]}).to_csv(path, index=False)
    with pytest.raises(DataError, match="bmep_bar") as err:
        read_recording(path, "generic")
    assert "vehicle_speed_kmh" in str(err.value) and str(path) in str(err.value)


def test_carobd_quirks(tmp_path, vehicle):
    # Misspelt header, empty units, padded values, a trailing comma, repeated time stamps.
    header = (
        "ENGINE_RUN_TINE (),ENGINE_RPM (),VEHICLE_SPEED (),THROTTLE (),ENGINE_LOAD (),"
        "COOLANT_TEMPERATURE ()\n"
    )
    rows = [
        "0.000000, 0.000000, 0.000000, 17.6, 0.000000, 25.000000,\n",
        "2.000000, 800.000000, 0.000000, 17.6, 30.000000, 25.000000,\n",
        "2.000000, 810.000000, 0.000000, 17.6, 31.000000, 26.000000,\n",
        "4.000000, 2000.000000, 40.000000, 30.0, 60.000000, 27.000000,\n",
    ]
    path = tmp_path / "live.csv"
    path.write_text(header + "".join(rows))
    df = read_recording(path, "carobd", vehicle)
    assert list(df["time_s"]) == [0.0, 2.0, 4.0]
    assert list(df["engine_speed_rpm"]) == [0.0, 810.0, 2000.0]  # last row of a stamp kept
    assert list(df["engine_running"]) == [0.0, 1.0, 1.0]
    assert df["bmep_bar"].iloc[0] == 0.0
    assert 0 < df["bmep_bar"].iloc[1] < df["bmep_bar"].iloc[2]  # more air, more load
    assert (df["ambient_temp_degC"] == 27.0).all()
    assert list(df["coolant_engine_out_degC"]) == [25.0, 26.0, 27.0]


def test_kit_sparse_rows_are_held(tmp_path, vehicle):
    header = (
        "Time,Engine Coolant Temperature [Â°C],Engine RPM [RPM],Vehicle Speed Sensor [km/h],"
        "Air Flow Rate from Mass Flow Sensor [g/s],Ambient Air Temperature [Â°C],"
        "Accelerator Pedal Position D [%]\n"
    )
    rows = [
        "23:59:58.0,24,,,,,\n",
        "23:59:58.5,24,900,,,,\n",
        "23:59:59.0,24,900,0,,,\n",
        "23:59:59.5,24,900,0,8.0,,\n",
        "00:00:00.0,24,900,0,8.0,15,\n",
        "00:00:00.5,24,900,0,8.0,15,20\n",
        "00:00:01.0,25,,10,,,\n",
    ]
    path = tmp_path / "kit.csv"
    path.write_text(header + "".join(rows), encoding="utf-8")
    df = read_recording(path, "kit-seat-leon", vehicle)
    # Rows before every PID had a value are dropped; midnight is crossed without a jump.
    assert list(df["time_s"]) == [0.0, 0.5, 1.0]
    assert list(df["vehicle_speed_kmh"]) == [0.0, 0.0, 10.0]
    assert list(df["engine_speed_rpm"]) == [900.0, 900.0, 900.0]
    assert df["coolant_engine_out_degC"].iloc[-1] == 25.0


def test_bmep_inverts_the_fuel_power_map(vehicle):
    hi = vehicle.thermal.heat_input
    i = 3  # a speed breakpoint: the map value there is exact
    speed = hi.speed_breakpoints_rad_s[i]
    for j in range(1, len(hi.bmep_breakpoints_Pa) - 1):
        fuel_W = hi.fuel_power_W[i][j]
        e = vehicle.engine
        mdot_air = fuel_W / e.fuel_lhv_J_per_kg * e.stoichiometric_afr * 2.0
        bmep = bmep_from_air_flow(np.array([mdot_air]), np.array([speed]), vehicle, 2.0)[0]
        expected = min(hi.bmep_breakpoints_Pa[j], e.full_load_bmep_Pa)
        assert bmep == pytest.approx(expected, rel=1e-9)


def test_import_cli_writes_a_log(tmp_path, capsys):
    table = _generic_csv(tmp_path / "g.csv")
    out = tmp_path / "g.blf"
    assert main(["import", str(table), "--preset", "generic", "--out", str(out)]) == 0
    assert "frames" in capsys.readouterr().out
    assert len(list(read_frames([out]))) == 2501 + 501 + 501


def test_import_cli_error_line(tmp_path, capsys):
    path = tmp_path / "bad.csv"
    path.write_text("a,b\n1,2\n")
    rc = main(["import", str(path), "--preset", "generic", "--out", str(tmp_path / "x.log")])
    assert rc == 2
    assert capsys.readouterr().err.startswith("error: ")


@pytest.mark.data
@pytest.mark.parametrize(
    ("preset", "name"),
    [
        ("carobd", "carobd/live12.csv"),
        ("kit-seat-leon", "kit_seat_leon/2018-02-26_Seat_Leon_RT_RT_Frei.csv"),
    ],
)
def test_real_recordings_import(shared_data, vehicle, db, preset, name):
    df = read_recording(shared_data / name, preset, vehicle)
    assert df["time_s"].is_monotonic_increasing and df["time_s"].iloc[-1] > 500
    assert df[["engine_speed_rpm", "bmep_bar", "vehicle_speed_kmh"]].notna().all().all()
    assert df["bmep_bar"].between(-5, vehicle.engine.full_load_bmep_Pa / 1e5).all()
    running = df["engine_running"] == 1
    # Driving needs positive load on average (a sign error or a wrong unit would not).
    assert 0.2 < df.loc[running, "bmep_bar"].mean() < 8
    assert "coolant_engine_out_degC" in df.columns
