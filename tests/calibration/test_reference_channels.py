"""Calibration on reference channels (test-bed head thermocouples): the channel path, the checks
that keep a broken thermocouple out, the reference stage's identifiability, the anchoring
priors and the posterior in the calibrated vehicle file."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest

from vtms_ecu.calibration import anchoring, plant
from vtms_ecu.calibration import fit as ft
from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration.channels import (
    Sensor,
    parse_channel_map,
    screen_reference,
    sensor_response,
)
from vtms_ecu.calibration.data import Recording, read_recording
from vtms_ecu.calibration.matrix import plant_setup
from vtms_ecu.calibration.vehicle_file import read_mapping, solid_cp, write_vehicle
from vtms_ecu.cli.main import main
from vtms_ecu.errors import ConfigError
from vtms_ecu.model.effects import first_order_lag
from vtms_ecu.model.simulate import Trace
from vtms_ecu.model.uncertainty import Uncertainty
from vtms_ecu.vehicle import load_vehicle, reference_vehicle_path

VB, HJ, CH = "valve_bridge_degC", "head_jacket_coolant_degC", "coolant_engine_out_degC"
REFERENCE = [p.name for p in cp.PARAMETERS if p.stage == "reference"]


@pytest.fixture(scope="module")
def vehicle():
    return load_vehicle()


def test_channel_map_names_a_column_and_a_node():
    assert parse_channel_map(["liner_tc_degC=block_liner"]) == {"liner_tc_degC": "block_liner"}
    for bad, match in (
        ("liner_tc_degC=liner", "unknown node 'liner'"),
        ("liner_tc_degC", "not COLUMN=NODE"),
        ("liner_rpm=block_liner", "temperature column"),
    ):
        with pytest.raises(ConfigError, match=match):
            parse_channel_map([bad])


def test_sensor_response_is_the_exact_first_order_lag():
    t = np.arange(0.0, 300.0, 2.0)
    u = 300.0 + 50.0 * (t > 40) + 0.2 * t
    np.testing.assert_allclose(sensor_response(t, u, 7.0), first_order_lag(t, u, 7.0), atol=1e-9)
    assert sensor_response(t, u, 0.0) is u


def _bench_trace(hold_s: int = 240, amb_K: float = 298.15) -> Trace:
    """A short operating-point map: speeds and loads held, an engine-off phase between; the
    bed's blower gives the radiator 50 km/h of air (the fan's on-off cycling at standstill
    would make the coolant's path, and so every fit of it, rough)."""
    rpm, bar = [np.zeros(20)], [np.zeros(20)]
    for n, loads in ((1500.0, (2.0, 8.0, 14.0)), (3000.0, (12.0, 6.0, 2.0))):
        for b in loads:
            rpm.append(np.full(hold_s, n))
            bar.append(np.full(hold_s, b))
        rpm.append(np.zeros(300))
        bar.append(np.zeros(300))
    r, b = np.concatenate(rpm), np.concatenate(bar)
    t = np.arange(len(r), dtype=np.float64)
    air = np.full(len(t), 50.0 / 3.6)
    return Trace(t, r * np.pi / 30, b * 1e5, air, r > 0, np.full(len(t), amb_K))


def _model_data(setup, values, trace, seed, noise=(0.05, 0.2, 0.1)):
    """Data from the model itself at known values, each channel through its sensor + noise."""
    rec = Recording("bench", trace, {CH: np.full(len(trace.time_s), trace.temp_ambient_K[0])})
    rec = dataclasses.replace(rec, measured_K={ch: rec.measured_K[CH] for ch in (CH, VB, HJ)})
    pred = ft.predict(setup, ft.Candidate({**cp.defaults(), **values}), rec)
    rng = np.random.default_rng(seed)
    meas = {ch: pred.model_K[ch] + rng.normal(0.0, s, len(trace.time_s))
            for ch, s in zip((CH, VB, HJ), noise, strict=True)}  # fmt: skip
    return Recording("bench", trace, meas)


def _reference_setup(vehicle):
    sensors = {
        CH: Sensor(CH, "engine_outlet", 0.05, 0.0, "stated"),
        VB: Sensor(VB, "valve_bridge", 0.2, 1.0, "stated"),
        HJ: Sensor(HJ, "head_jacket", 0.1, 3.0, "stated"),
    }
    setup = dataclasses.replace(plant_setup(vehicle, 2.0), channels=(CH, VB, HJ), sensors=sensors,
                                uncertainty=vehicle.uncertainty)  # fmt: skip
    return setup


# Known values of the head, away from the file's by 1-2 prior sigmas.
HEAD = {"split_head": 1.15, "split_valve_bridge": 1.4, "split_load_exponent": 0.3,
        "htc_valve_bridge": 0.75, "htc_head_floor": 1.6}  # fmt: skip


def test_reference_stage_recovers_the_head_from_a_bench_map(vehicle):
    """Identifiability: on a bench map (steady points, a transient between, engine-off
    phases) the reference stage recovers known values of data from the model itself."""
    setup = _reference_setup(vehicle)
    assert setup.stages() == ("warmup", "hot", "thermostat", "reference")
    rec = _model_data(setup, HEAD, _bench_trace(), 1)
    names = ft.stage_names("reference")
    r = ft.fit(setup, [rec], "reference", names, cp.defaults(), max_nfev=25)
    # 5 % (0.05 on the exponents): 0.2 K of thermocouple noise on a 40-90 K lead, and the
    # prior's pull towards the file over a few independent samples per steady point.
    for name, truth in HEAD.items():
        assert r.values[name] == pytest.approx(truth, rel=0.05, abs=0.05), name
    # The data's speed exponent is the file's 0: the two speeds of the map find it there.
    assert abs(r.values["split_speed_exponent"]) < 0.05
    for name in names:  # every parameter's posterior narrower than its prior
        assert 0.0 < r.posterior[name] < 0.5 * vehicle.uncertainty.std(name), name
    # The stage fits the leads over the coolant, each at its thermocouple's noise (the fit
    # leaves no more: the data are the model's).
    lead = r.weights[ft.lead_key(VB)]
    assert lead["sigma_K"] < 0.3
    # The report's figure: rounded to 4 digits by ChannelWeight.as_dict.
    assert lead["noise_K"] == pytest.approx(np.hypot(0.2, 0.05), abs=5e-5)


def test_a_prior_holds_a_parameter_the_data_cannot_see(vehicle):
    """At the split law's reference speed (2000 rpm) the speed exponent changes nothing: the
    prior holds it at the file's value, while the load exponent is found from the loads."""
    setup = _reference_setup(vehicle)
    n = 3 * 300
    t = np.arange(float(n))
    bar = np.repeat([2.0, 8.0, 14.0], 300)
    trace = Trace(t, np.full(n, 2000.0 * np.pi / 30), bar * 1e5, np.full(n, 50.0 / 3.6),
                  np.ones(n, dtype=bool), np.full(n, 298.15))  # fmt: skip
    rec = _model_data(setup, {"split_speed_exponent": 0.6, "split_load_exponent": 0.3}, trace, 2)
    names = ["split_speed_exponent", "split_load_exponent"]
    r = ft.fit(setup, [rec], "reference", names, cp.defaults(), max_nfev=10)
    # Held at the file's 0: the data neither move it nor narrow it.
    assert r.values["split_speed_exponent"] == pytest.approx(0.0, abs=1e-6)
    prior = vehicle.uncertainty.std("split_speed_exponent")
    assert r.posterior["split_speed_exponent"] == pytest.approx(prior, rel=0.01)
    # 0.05: 0.2 K of thermocouple noise on the lead at three steady points.
    assert r.values["split_load_exponent"] == pytest.approx(0.3, abs=0.05)
    assert r.posterior["split_load_exponent"] < 0.5 * prior


@pytest.mark.xfail(
    strict=True,
    reason="fit.fit's channel weights: the start's linearisation expects 11.8 K left (the "
    "warm-up is far from linear in the heat), the prior pulls the solve to 0.76, the reweight "
    "at that solution (17.8 K, 3 independent samples) discounts the data further: 0.911 where "
    "the data reach 1.8 K rms at the bound 0.3",
)
def test_a_parameter_pushed_to_its_bound_is_a_suspect(vehicle):
    """Data with 60 % less heat than the maps: the fit ends at the bound, the report says so."""
    setup = dataclasses.replace(plant_setup(vehicle, 2.0), uncertainty=vehicle.uncertainty)
    rec = plant.run_plant(vehicle, "nedc", 20.0, (), 0).recording
    data = _model_data(setup, {"heat_input_scale": 0.25}, rec.trace, 3)
    data = Recording(rec.name, rec.trace, {CH: data.measured_K[CH]})
    r = ft.fit(setup, [data], "warmup", ["heat_input_scale"], cp.defaults(), max_nfev=15)
    assert r.values["heat_input_scale"] == pytest.approx(0.3, abs=1e-3)  # the lower bound
    found = anchoring.findings(r.values, vehicle.uncertainty, ["heat_input_scale"])
    assert [f.parameter for f in found] == ["heat_input_scale"]
    f = found[0]
    assert f.at_bound and f.z < -3.0 and f.meaning.startswith("the data want 70 % less heat")
    # Within its prior and inside its bounds: no finding.
    assert not anchoring.findings({"heat_input_scale": 1.2}, vehicle.uncertainty,
                                  ["heat_input_scale"])  # fmt: skip


def test_the_posterior_is_written_to_the_vehicle_file_and_read_back(tmp_path, vehicle):
    data = read_mapping(reference_vehicle_path())
    values = {**cp.defaults(), **HEAD, "heat_input_scale": 1.1, "split_speed_exponent": -0.2}
    std = {"heat_input_scale": 0.02, "split_head": 0.05, "htc_valve_bridge": 0.08}
    corr = {a: {b: (1.0 if a == b else -0.6 if "head" in a + b else 0.2) for b in std}
            for a in std}  # fmt: skip
    table = anchoring.posterior_uncertainty(
        vehicle.uncertainty, std, corr, "posterior of the test", ["htc_valve_bridge"]
    )
    path = tmp_path / "v.toml"
    write_vehicle(path, data, values, (), "test", table)
    loaded = load_vehicle(path)
    u = loaded.uncertainty
    assert u.std("heat_input_scale") == pytest.approx(0.02)
    assert u.std("split_head") == pytest.approx(0.05)
    src = {p.name: p.source for p in u.priors}
    assert src["heat_input_scale"].startswith("posterior of the test")
    # The suspect keeps its prior; untouched parameters keep theirs with their source.
    assert u.std("htc_valve_bridge") == vehicle.uncertainty.std("htc_valve_bridge")
    assert u.std("radiator_ua") == vehicle.uncertainty.std("radiator_ua")
    i, j = u.names.index("heat_input_scale"), u.names.index("split_head")
    assert u.correlation[i][j] == pytest.approx(-0.6, abs=2e-3)
    assert dict(u.limits_K) == dict(vehicle.uncertainty.limits_K)
    # The head's values are folded in as the model would apply them.
    base = dataclasses.replace(vehicle.thermal, effects=())
    expected = cp.apply(base, values, solid_cp(data))
    got = loaded.thermal
    assert dict(got.heat_input.split) == pytest.approx(dict(expected.heat_input.split))
    assert got.heat_input.split_law == expected.heat_input.split_law
    for a, b in zip(got.convection, expected.convection, strict=True):
        assert a.floor_W_per_K == pytest.approx(b.floor_W_per_K)
        assert a.ref_W_per_K == pytest.approx(b.ref_W_per_K)
    for a, b in zip(got.conduction, expected.conduction, strict=True):
        assert a[2] == pytest.approx(b[2])


def _thermocouple_recording(vehicle, seed=0):
    run = plant.run_plant(vehicle, "nedc", 20.0, (), seed, reference=True)
    return run.recording


def _steady_index(rec, after: int) -> int:
    """A sample after `after` with speed and load steady for 20 s around it."""
    rpm = rec.trace.engine_speed_rad_s * 30 / np.pi
    bar = rec.trace.bmep_Pa / 1e5
    for i in range(after, len(rpm) - 60):
        w = slice(i - 10, i + 50)
        if np.ptp(rpm[w]) < 50 and np.ptp(bar[w]) < 0.3 and rec.trace.engine_running[w].all():
            return i + 5
    raise AssertionError("no steady stretch")


def test_broken_thermocouples_are_excluded_and_said_why(vehicle):
    rec = _thermocouple_recording(vehicle)
    sensors = {VB: Sensor(VB, "valve_bridge", 0.2, 1.0, "stated"),
               HJ: Sensor(HJ, "head_jacket", 0.1, 3.0, "stated")}  # fmt: skip
    _, none = screen_reference([rec], sensors)
    assert none == []  # sound thermocouples pass every check
    vb = rec.measured_K[VB].copy()
    vb[100:130] = np.nan  # a gap
    vb[300:420] = vb[299]  # open circuit: the logger holds the last reading for 120 s
    j = _steady_index(rec, 500)
    vb[j : j + 30] += 40.0  # a moved junction: a step up and back at a steady point
    vb[800] = 1372.0 + 273.15  # the open-circuit rail of a type K input
    hj = first_order_lag(rec.trace.time_s, rec.measured_K[HJ], 90.0)  # come loose: 90 s lag
    broken = Recording(rec.name, rec.trace, {**rec.measured_K, VB: vb, HJ: hj}, rec.signals)
    out, found = screen_reference([broken], sensors)
    by = {(e.channel, e.reason): e for e in found}
    assert set(by) == {(VB, "gap"), (VB, "stuck"), (VB, "jump"), (VB, "out_of_range"), (HJ, "lag")}
    assert (by[VB, "gap"].t0_s, by[VB, "gap"].samples) == (100.0, 30)
    assert by[VB, "stuck"].t0_s == 299.0 and by[VB, "stuck"].samples == 121
    assert (by[VB, "jump"].t0_s, by[VB, "jump"].samples) == (float(j), 30)
    assert (by[VB, "out_of_range"].t0_s, by[VB, "out_of_range"].samples) == (800.0, 1)
    assert "late" in by[HJ, "lag"].detail
    m = out[0].measured_K
    assert np.isnan(m[VB][[100, 350, j + 10, 800]]).all()
    assert np.isfinite(m[VB][[50, 500, j + 40]]).all()
    assert np.isnan(m[HJ]).all()  # the whole lagging channel is out
    assert np.array_equal(m[CH], rec.measured_K[CH])  # the production sensor is not checked


def test_calibrate_fits_thermocouples_end_to_end(tmp_path, vehicle, capsys):
    """A bench table with head thermocouples (one of them open for two minutes) and a
    `--channel-map` column: the fit uses them, the report and the calibrated file say how."""
    rec = _thermocouple_recording(vehicle, 1)
    df = pd.DataFrame(rec.signals)
    df["liner_tc_degC"] = df[HJ] + 0.5  # a further thermocouple, mapped to a node by hand
    df.loc[300:420, VB] = df.loc[299, VB]  # open circuit: held for 121 s (NEDC: driving)
    cal = tmp_path / "bench.csv"
    df.to_csv(cal, index=False)
    got = read_recording(cal, channel_map={"liner_tc_degC": "head_jacket"})
    assert set(got.measured_K) == {CH, VB, HJ, "liner_tc_degC"}
    out = tmp_path / "out"
    rc = main(["calibrate", str(cal), "--vehicle", str(reference_vehicle_path()), "--out",
               str(out), "--quick", "--rounds", "0", "--dt", "4", "--workers", "1",
               "--channel-map", "liner_tc_degC=head_jacket",
               "--sensor-lag", f"{VB}=1.5"])  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    assert "excluded bench[:" in text and "stuck" in text
    rep = json.loads((out / "report.json").read_text())
    assert rep["channels"][0] == CH and set(rep["channels"]) == {CH, VB, HJ, "liner_tc_degC"}
    assert rep["sensors"][VB]["tau_s"] == 1.5 and rep["sensors"][HJ]["tau_s"] == 3.0
    assert 0.1 < rep["sensors"][VB]["noise_K"] < 0.4  # the plant's 0.2 K, estimated
    for part in ("uncalibrated", "baseline", "final"):
        assert set(rep[part]["metrics"]["calibration"]) == set(rep["channels"])
    assert [s["stage"] for s in rep["baseline"]["stages"]] == [
        "warmup", "hot", "thermostat", "reference", "all"]  # fmt: skip
    stuck = [e for e in rep["reference_exclusions"] if e["reason"] == "stuck"]
    assert stuck and stuck[0]["channel"] == VB and stuck[0]["t0_s"] == pytest.approx(299, abs=1)
    assert set(rep["priors"]) >= set(REFERENCE)
    md = (out / "report.md").read_text()
    for section in ("## Channels", "## Reference samples excluded", "## Priors and posterior",
                    "## Suspect parameters", "## Energy balance"):  # fmt: skip
        assert section in md
    assert f"| calibration | {VB} |" in md  # before / after on the thermocouple
    loaded = load_vehicle(rep["vehicle_file"])
    src = {p.name: p.source for p in loaded.uncertainty.priors}
    fitted = [n for n in rep["priors"] if n not in {f["parameter"] for f in rep["findings"]}]
    for n in fitted:
        assert src[n].startswith("posterior of vtms-ecu calibrate"), n
        assert loaded.uncertainty.std(n) <= vehicle.uncertainty.std(n)


def test_calibrate_rejects_a_bad_channel_map_in_one_line(tmp_path, vehicle, capsys):
    rec = _thermocouple_recording(vehicle)
    cal = tmp_path / "bench.csv"
    pd.DataFrame(rec.signals).to_csv(cal, index=False)
    for extra, needle in ((["--channel-map", "x_degC=nowhere"], "unknown node 'nowhere'"),
                          (["--channel-map", "x_degC=oil"], "no column x_degC")):  # fmt: skip
        rc = main(["calibrate", str(cal), "--vehicle", str(reference_vehicle_path()), "--out",
                   str(tmp_path / "o"), *extra])  # fmt: skip
        assert rc == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and needle in err and len(err.strip().splitlines()) == 1


def test_coolant_only_setups_keep_their_stages(vehicle):
    setup = plant_setup(vehicle, 2.0)
    assert setup.stages() == ("warmup", "hot", "thermostat")
    assert not set(ft.joint_names(setup)) & set(REFERENCE)
    assert Uncertainty.default().names == tuple(p.name for p in cp.PARAMETERS)
