"""The plant's physics: energy closes, steady states are plausible, effects act as their
physics says, runs are deterministic, and the plant is not the model."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from vtms_ecu.model.driver import drive
from vtms_ecu.sim import PLANT_EFFECTS, ROUTES, Plant, PlantInputs, make_effects, run_route
from vtms_ecu.sim.layout import IDX

C = 273.15
RPM = math.pi / 30
DT = 0.5  # the plant is stable at any dt; 0.5 s keeps these runs short


def _steady(vehicle, rpm, bmep_bar, kmh, seconds=2400.0, dt=1.0):
    n = int(seconds / dt) + 1
    one = np.ones(n)
    inp = PlantInputs(
        np.arange(n) * dt, one * rpm * RPM, one * bmep_bar * 1e5, one, 0 * one,
        one * kmh / 3.6, one * (25 + C), 0 * one,
    )  # fmt: skip
    return Plant(vehicle).simulate(inp)


@pytest.fixture(scope="module")
def wltc_base(vehicle):
    return run_route(vehicle, ROUTES["wltc"](10.0), dt_s=DT)


def test_energy_closes_to_round_off_with_every_effect_on(vehicle):
    route = ROUTES["urban"](5.0, tuple(PLANT_EFFECTS))
    tr = run_route(vehicle, route, dt_s=DT).trace
    throughput = sum(abs(v) for v in tr.energy_J.values())
    assert throughput > 1e6  # a real run, megajoules through the boundaries
    # stored = in - out; the implicit step books its boundaries at the new temperatures, so
    # only the floating-point sum remains (1e-12 relative on ~1e7 J).
    assert abs(tr.energy_residual_J) <= 1e-12 * throughput * len(tr.time_s)
    assert set(tr.energy_J) >= {"gas", "port", "friction", "radiator", "underhood",
                                "heater_air", "egr_gas", "gearbox_losses"}  # fmt: skip


def test_rated_power_steady_state_is_plausible(vehicle):
    tr = _steady(vehicle, 3750, 18.9, 160)
    T = tr.temps_K[-1] - C
    op = tr.op
    # Woschni calibration: 12-18 % of the fuel crosses the walls at rated power (Heywood ch. 12).
    wall = tr.energy_J["gas"] / (op.fuel_W[:-1].sum() * 1.0)
    assert 0.10 <= wall <= 0.18
    # Aluminium diesel heads at rated power: valve bridge 220-300 degC at the flame face, the
    # thermocouple 5 mm deep some 30-60 K cooler; exhaust valves 600-800 degC; sump oil with an
    # oil cooler 110-145 degC; the thermostat regulates the outlet within its 88-102 degC range.
    assert 220 <= T[IDX["vb_face"]] <= 300
    assert 170 <= T[IDX["vb_tc"]] <= 250
    assert 600 <= T[IDX["exhaust_valves"]] <= 800
    assert 110 <= T[IDX["sump_oil"]] <= 145
    assert 88 <= T[IDX["outlet"]] <= 102 and 0.05 < tr.lift[-1] < 1.0
    # where the coolant stagnates it runs hotter than the main flow at full heat
    assert T[IDX["head_dead"]] > T[IDX["head_main_2"]] + 3


def test_idle_steady_state_is_plausible(vehicle):
    tr = _steady(vehicle, 800, 0.3, 0)
    T = tr.temps_K[-1] - C
    # At idle 35-60 % of a little fuel goes into the walls, and the bridge sits a few K above
    # the coolant.
    wall = tr.energy_J["gas"] / tr.op.fuel_W[:-1].sum()
    assert 0.35 <= wall <= 0.6
    assert 0 < T[IDX["vb_tc"]] - T[IDX["outlet"]] < 20
    assert T[IDX["outlet"]] < 95  # idle heat alone barely opens the thermostat


# effect -> (sign of its effect on the mean outlet coolant over the WLTC, extra check)
DIRECTIONS = {
    "cabin_heater": -1,  # takes heat out through the heater core
    "egr_cooler": +1,  # brings exhaust heat in at part load
    "underhood_convection": -1,  # more heat lost from the outer surfaces
    "transmission_oil_warmer": -1,  # charges the gearbox during the warm-up
    "early_thermostat": -1,  # regulates lower
    "radiator_fouling": +1,  # rejects less once the thermostat opens
}


@pytest.mark.parametrize("name", sorted(DIRECTIONS))
def test_each_effect_moves_the_coolant_the_way_its_physics_says(vehicle, wltc_base, name):
    run = run_route(vehicle, ROUTES["wltc"](10.0, (name,)), dt_s=DT)
    base, eff = wltc_base.truth, run.truth
    d = eff["coolant_engine_out_degC"] - base["coolant_engine_out_degC"]
    warm = base["thermostat_lift"] < 0.01  # the warm-up, before the thermostat first opens
    warm &= base["time_s"] < base["time_s"][base["thermostat_lift"] >= 0.01].min()
    assert np.sign(d.mean()) == DIRECTIONS[name] and abs(d.mean()) > 0.1  # beyond noise-free 0
    if name == "radiator_fouling":
        # no radiator flow in the warm-up: no effect there; afterwards the thermostat opens wider
        assert np.abs(d[warm]).max() < 1e-6
        assert (
            eff["thermostat_lift"].iloc[-300:].mean() > base["thermostat_lift"].iloc[-300:].mean()
        )
    if name == "early_thermostat":
        first = eff["time_s"][eff["thermostat_lift"] >= 0.01].min()
        assert first < base["time_s"][base["thermostat_lift"] >= 0.01].min() - 60
    if name in ("cabin_heater", "transmission_oil_warmer", "egr_cooler"):
        assert np.sign(d[warm].mean()) == DIRECTIONS[name]  # already in the warm-up


def test_unknown_effect_is_named():
    with pytest.raises(ValueError, match="choose from"):
        make_effects(["flux_capacitor"])


def test_runs_are_deterministic_and_the_seed_moves_only_the_noise(vehicle):
    route = ROUTES["urban"]()
    a = run_route(vehicle, route, dt_s=1.0, seed=3)
    b = run_route(vehicle, route, dt_s=1.0, seed=3)
    c = run_route(vehicle, route, dt_s=1.0, seed=4)
    assert a.table.equals(b.table) and a.truth.equals(b.truth)
    assert a.truth.equals(c.truth)
    assert not a.table["valve_bridge_degC"].equals(c.table["valve_bridge_degC"])
    # the readings scatter about the (lagged) truth by the thermocouple's 0.3 K
    err = a.table["valve_bridge_degC"] - c.table["valve_bridge_degC"]
    assert np.std(err) == pytest.approx(0.3 * np.sqrt(2), rel=0.15)  # 1500 samples: ~4 %


def test_the_plant_is_not_the_model(vehicle, wltc_base):
    from vtms_ecu.model.network import Model, State
    from vtms_ecu.model.params import HEAD_JACKET, VALVE_BRIDGE
    from vtms_ecu.model.simulate import Trace, simulate

    route = ROUTES["wltc"](10.0)
    t = np.arange(len(route.speed_kmh), dtype=float)
    d = drive(t, route.speed_kmh / 3.6, vehicle.driveline)
    res = simulate(Model(vehicle.thermal), Trace.from_drive(d, 10 + C), DT, State.uniform(10 + C))
    truth = wltc_base.truth
    for node, column, floor_K in ((VALVE_BRIDGE, "valve_bridge_degC", 5.0),
                                  (HEAD_JACKET, "head_jacket_coolant_degC", 1.0)):  # fmt: skip
        model = np.interp(truth["time_s"], res.time_s, res.temps_K[:, node]) - C
        rmse = float(np.sqrt(np.mean((model - truth[column]) ** 2)))
        # the thermocouples' noise is 0.3 K: a shared structure would agree far closer
        assert rmse > floor_K, (column, rmse)


def test_bench_map_holds_each_point_until_steady(vehicle):
    route = ROUTES["bench_map"]()
    short = dataclasses.replace(route, bench=route.bench[:3])  # warm-up and two points
    run = run_route(vehicle, short, dt_s=1.0)
    tb = run.table
    for step in short.bench[1:]:
        at = np.isclose(tb["engine_speed_rpm"], step.speed_rpm) & np.isclose(
            tb["bmep_bar"], step.bmep_bar
        )
        held = tb[at]
        assert len(held) >= step.hold_s  # at least its minimum hold
        last = run.truth.loc[held.index[-60:]]
        assert np.ptp(last["valve_bridge_degC"]) < 0.3 + 0.05  # steady by the bench's rule


def test_results_converge_as_dt_shrinks(vehicle):
    """Implicit Euler is first order: the error against a fine step halves with dt."""
    route = ROUTES["urban"](25.0)
    route = dataclasses.replace(route, speed_kmh=route.speed_kmh[:600])
    runs = {dt: run_route(vehicle, route, dt_s=dt).truth for dt in (0.1, 0.5, 1.0)}
    for column in ("valve_bridge_degC", "head_jacket_coolant_degC", "coolant_engine_out_degC"):
        fine = runs[0.1][column]
        e05 = float(np.sqrt(np.mean((runs[0.5][column] - fine) ** 2)))
        e10 = float(np.sqrt(np.mean((runs[1.0][column] - fine) ** 2)))
        # first order: e(1.0) / e(0.5) ~ (1.0 - 0.1) / (0.5 - 0.1) = 2.25; 1.5 leaves room for
        # the thermostat's and the refresh's discrete events
        assert e10 > 1.5 * e05, column
        assert e10 < 2.0, column  # at dt = 1 s still within 2 K RMS of dt = 0.1 s
