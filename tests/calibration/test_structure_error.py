"""The structure error a calibrated vehicle file carries: from the validation recordings' lead
residuals where they show it, the source file's terms otherwise (never the posterior alone)."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from vtms_ecu.calibration import plant
from vtms_ecu.calibration.structure import fit_terms, upper_bound_factor
from vtms_ecu.calibration.vehicle_file import dumps, read_mapping
from vtms_ecu.cli.main import main
from vtms_ecu.vehicle import load_vehicle, reference_vehicle_path

VB, CH = "valve_bridge_degC", "coolant_engine_out_degC"


def test_the_terms_are_the_residual_less_the_parameters_part():
    rng = np.random.default_rng(3)
    lead = rng.uniform(0.0, 60.0, 40_000)
    post = np.full(lead.size, 1.5)  # the parameters' part, added by the service on its own
    e = rng.normal(0.0, np.sqrt(2.0**2 + 1.5**2 + (0.2 * lead) ** 2))
    std_K, fraction = fit_terms(e, post, lead)
    # 40 000 samples: the estimates' own scatter is ~1 % (the tolerance's reason)
    assert std_K == pytest.approx(2.0, rel=0.08)
    assert fraction == pytest.approx(0.2, rel=0.03)
    # A residual the parameters explain leaves no structure term.
    assert fit_terms(0.5 * e, np.full(lead.size, 30.0), lead) == (0.0, 0.0)
    # The 95 % upper bound of a variance: wide for one short route, 1 in the limit.
    k = [upper_bound_factor(n) for n in (1.0, 3.0, 10.0, 100.0, 1e5)]
    assert k[0] == np.inf and k[1] > k[2] > k[3] > k[4] > 1.0 and k[4] < 1.02


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    """A bench table, a validation table whose valve bridge leads the coolant by 60 % more
    than the model can (a head the network lumps), and a source file with structure terms
    and an undeclared coolant heat of its own."""
    vehicle = load_vehicle()
    d = tmp_path_factory.mktemp("structure")
    cal = d / "bench.csv"
    pd.DataFrame(plant.run_plant(vehicle, "nedc", 20.0, (), 1, reference=True).recording.signals
                 ).to_csv(cal, index=False)  # fmt: skip
    road = pd.DataFrame(
        plant.run_plant(vehicle, "nedc", 30.0, (), 2, reference=True).recording.signals
    )
    road[VB] = road[VB] + 0.6 * (road[VB] - road[CH])
    val = d / "road.csv"
    road.to_csv(val, index=False)
    data = read_mapping(reference_vehicle_path())
    data["uncertainty"]["structure"]["oil"]["std_K"] = 5.5
    data["uncertainty"]["structure"]["valve_bridge"]["lag_s"] = 7.0
    data["uncertainty"]["coolant_heat"]["std"] = 0.3
    src = d / "source.toml"
    src.write_text(dumps(data), encoding="utf-8")
    return cal, val, src


def _calibrate(bench, out, validate: bool) -> dict:
    cal, val, src = bench
    args = ["calibrate", str(cal), *(["--validate", str(val)] if validate else []),
            "--vehicle", str(src), "--out", str(out), "--quick", "--rounds", "0", "--dt", "4",
            "--workers", "1"]  # fmt: skip
    assert main(args) == 0
    return json.loads((out / "report.json").read_text())


def test_without_validation_data_the_source_files_terms_are_kept(bench, tmp_path):
    rep = _calibrate(bench, tmp_path, validate=False)
    source = load_vehicle(bench[2]).uncertainty
    got = load_vehicle(rep["vehicle_file"]).uncertainty
    assert got.structure == source.structure  # the source's own terms, not the defaults
    assert got.coolant_heat == source.coolant_heat
    assert rep["structure"]["evidence"] == []
    assert "No validation recordings given" in (tmp_path / "report.md").read_text()


def test_validation_residuals_set_the_valve_bridges_structure_error(bench, tmp_path):
    rep = _calibrate(bench, tmp_path, validate=True)
    source = {s.output: s for s in load_vehicle(bench[2]).uncertainty.structure}
    got = {s.output: s for s in load_vehicle(rep["vehicle_file"]).uncertainty.structure}
    ev = {e["output"]: e for e in rep["structure"]["evidence"]}
    assert ev["valve_bridge"]["decision"] == "larger"
    # The road's lead is 1.6 times the plant's, which the bench fits: the residual is ~0.6 of
    # the model's lead; the quick fit (6 evaluations) leaves the lead within some 20 %.
    assert 0.45 < got["valve_bridge"].lead_fraction < 0.8
    assert got["valve_bridge"].lead_fraction > source["valve_bridge"].lead_fraction
    assert got["valve_bridge"].source.startswith("vtms-ecu calibrate, validation on road")
    assert got["valve_bridge"].lag_s == 7.0  # what the open-loop validation cannot see: kept
    assert got["oil"] == source["oil"]  # no reference channel: the source file's
    md = (tmp_path / "report.md").read_text()
    assert "## Structure error" in md and "| valve_bridge |" in md
