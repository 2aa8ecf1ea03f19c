"""The measured recordings of ../shared/data as a small fleet of two vehicles."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from vtms_ecu.fleet import store
from vtms_ecu.fleet.runner import run_job
from vtms_ecu.fleet.spec import read_manifest
from vtms_ecu.vehicle import reference_vehicle_path

TRIPS = (
    ("carobd/live12.csv", "toyota", "carobd"),
    ("kit_seat_leon/2018-02-26_Seat_Leon_RT_RT_Frei.csv", "seat", "kit-seat-leon"),
)


def _vehicle_copy(folder: Path, vehicle_id: str) -> Path:
    """The reference vehicle's parameters under another id (no file of these cars yet)."""
    text = reference_vehicle_path().read_text()
    lines = [f'id = "{vehicle_id}"' if ln.startswith("id = ") else ln for ln in text.splitlines()]
    path = folder / f"{vehicle_id}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.mark.data
@pytest.mark.slow
def test_real_trips_of_two_vehicles_as_one_fleet(tmp_path: Path, shared_data: Path, client) -> None:
    for car in ("toyota", "seat"):
        _vehicle_copy(tmp_path, car)
    manifest = tmp_path / "fleet.csv"
    manifest.write_text(
        "path,vehicle,preset,tags\n"
        + "".join(f"{shared_data / p},{car}.toml,{preset},car={car}\n" for p, car, preset in TRIPS)
    )
    specs = read_manifest(manifest)
    summary = run_job(client, specs, tmp_path / "out").set_index("recording")
    assert (summary["status"] == "ok").all(), summary["reason"].to_dict()
    assert set(summary["vehicle"]) == {"toyota", "seat"}
    assert summary["tag.car"].to_dict() == {
        "live12": "toyota",
        "2018-02-26_Seat_Leon_RT_RT_Frei": "seat",
    }
    # Both trips are longer than ten minutes and carry the measured coolant temperature.
    assert (summary["duration_s"] > 600).all()
    assert summary["rmse_K"].notna().all()
    ticks = pd.read_parquet(tmp_path / "out" / store.TICKS)
    assert set(ticks["vehicle"]) == {"toyota", "seat"}
    assert set(ticks["recording"].astype(str)) == set(summary.index)
