"""Plant tables: the generic import reads them (extra columns as read), the CLI writes them."""

from __future__ import annotations

import numpy as np
import pandas as pd

from vtms_ecu.cli.main import main
from vtms_ecu.recordings import GENERIC_COLUMNS, read_frames, read_recording


def test_sim_plant_cli_writes_a_table_the_generic_import_reads(tmp_path, capsys):
    rc = main(
        ["sim", "plant", "--route", "urban", "--ambient", "20", "--out", str(tmp_path),
         "--dt", "1", "--fault", "valve_bridge_degC:gap:100:130", "--name", "u"]
    )  # fmt: skip
    assert rc == 0
    out = capsys.readouterr().out
    assert "energy balance residual" in out
    raw = pd.read_csv(tmp_path / "u.csv")
    truth = pd.read_csv(tmp_path / "u.truth.csv")
    assert list(truth["time_s"]) == list(raw["time_s"])
    assert set(GENERIC_COLUMNS) <= set(raw.columns)
    df = read_recording(tmp_path / "u.csv", "generic")
    for column in ("valve_bridge_degC", "head_jacket_coolant_degC", "oil_temp_degC"):
        assert column in df.columns
    gap = (df["time_s"] >= 100) & (df["time_s"] < 130)
    assert df.loc[gap, "valve_bridge_degC"].isna().all()  # a reference gap is not held over
    assert df.loc[~gap, "valve_bridge_degC"].notna().all()
    assert (df["ambient_temp_degC"] == 20).all()
    # and `vtms-ecu import --preset generic` turns it into a CAN log
    log = tmp_path / "u.log"
    assert main(["import", str(tmp_path / "u.csv"), "--preset", "generic", "--out", str(log)]) == 0
    assert sum(1 for _ in read_frames([log])) > 1000


def test_unknown_columns_pass_or_are_ignored(tmp_path):
    t = np.arange(10.0)
    df = pd.DataFrame(
        {
            "time_s": t,
            "engine_speed_rpm": 1000.0,
            "bmep_bar": 2.0,
            "vehicle_speed_kmh": 30.0,
            "ambient_temp_degC": 20.0,
            "liner_tc_degC": np.where(t == 4, np.nan, 100 + t),
            "operator_note": "ok",
        }
    )
    df.to_csv(tmp_path / "x.csv", index=False)
    got = read_recording(tmp_path / "x.csv", "generic")
    assert "operator_note" not in got.columns  # text: dropped without error
    assert np.isnan(got["liner_tc_degC"][4]) and got["liner_tc_degC"][5] == 105  # as read


def test_the_cli_lists_every_route_and_effect_of_the_registries():
    from vtms_ecu.cli.sim import EFFECT_NAMES, ROUTE_NAMES
    from vtms_ecu.sim import PLANT_EFFECTS, ROUTES

    assert set(ROUTE_NAMES) == set(ROUTES) and set(EFFECT_NAMES) == set(PLANT_EFFECTS)
