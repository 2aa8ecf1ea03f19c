"""Physics of the thermal network: analytic cases, conservation, integrator properties."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vtms_ecu.model.network import Inputs, Model, State, thermostat_step
from vtms_ecu.model.params import (
    BLOCK_LINER,
    BYPASS,
    COOLANT,
    CRANKCASE,
    ENGINE_OUTLET,
    HEAD_JACKET,
    NODE_INDEX,
    NODES,
    RADIATOR,
    VALVE_BRIDGE,
    ThermalParams,
)
from vtms_ecu.vehicle import load_vehicle

RPM = math.pi / 30.0
AMBIENT_K = 293.15


@pytest.fixture(scope="module")
def params() -> ThermalParams:
    return load_vehicle().thermal


@pytest.fixture(scope="module")
def model(params: ThermalParams) -> Model:
    return Model(params)


def isolated(params: ThermalParams, **changes: object) -> ThermalParams:
    """The reference network with every link cut (no conduction, zero convection, no losses)."""
    no_links = tuple(
        dataclasses.replace(c, floor_W_per_K=0.0, ref_W_per_K=0.0) for c in params.convection
    )
    base = dataclasses.replace(
        params, conduction=(), convection=no_links, ambient_W_per_K=(0.0,) * len(NODES)
    )
    return dataclasses.replace(base, **changes)


def engine_off(ambient_K: float = AMBIENT_K) -> Inputs:
    return Inputs(0.0, 0.0, 0.0, ambient_K, False)


def run(model: Model, state: State, inputs: Inputs, dt_s: float, seconds: float) -> State:
    for _ in range(round(seconds / dt_s)):
        state, _ = model.step(state, inputs, dt_s)
    return state


def test_one_mass_cools_along_the_analytic_exponential(params: ThermalParams) -> None:
    loss = 8.0
    ambient = [0.0] * len(NODES)
    ambient[CRANKCASE] = loss
    p = isolated(params, ambient_W_per_K=tuple(ambient))
    m = Model(p)
    t0 = 373.15
    state = State.from_temps(np.full(len(NODES), t0), t0, 0.0)
    tau = p.capacity_J_per_K[CRANKCASE] / loss
    for seconds in (600.0, 3600.0, 4 * 3600.0):
        s = run(m, state, engine_off(), 10.0, seconds)
        exact = AMBIENT_K + (t0 - AMBIENT_K) * math.exp(-seconds / tau)
        # trapezoidal error per step ~ (h/tau)^3 / 12 with h/tau ~ 3e-4: far below 1 mK
        assert s.temps_K[CRANKCASE] == pytest.approx(exact, abs=1e-3)
        others = np.delete(s.temps_K, CRANKCASE)
        assert np.all(others == t0), "isolated nodes must not change"


def test_two_node_network_reaches_its_analytic_steady_state(params: ThermalParams) -> None:
    g_link, g_loss = 40.0, 12.0
    ambient = [0.0] * len(NODES)
    ambient[CRANKCASE] = g_loss
    friction = dataclasses.replace(params.friction, viscosity_exponent=0.0, oil_share=0.0)
    heat = dataclasses.replace(params.heat_input, scale=0.0)
    p = isolated(
        params,
        conduction=((BLOCK_LINER, CRANKCASE, g_link),),
        ambient_W_per_K=tuple(ambient),
        friction=friction,
        heat_input=heat,
    )
    m = Model(p)
    inputs = Inputs(1500 * RPM, 0.0, 0.0, AMBIENT_K, True)
    q = m.friction_power_W(1500 * RPM, AMBIENT_K)
    assert q > 100.0
    state = run(m, State.uniform(AMBIENT_K), inputs, 20.0, 5 * 24 * 3600.0)
    t_crankcase = AMBIENT_K + q / g_loss
    t_liner = t_crankcase + q / g_link
    assert state.temps_K[CRANKCASE] == pytest.approx(t_crankcase, rel=1e-6)
    assert state.temps_K[BLOCK_LINER] == pytest.approx(t_liner, rel=1e-6)


def test_zero_flow_means_zero_advective_transport(params: ThermalParams) -> None:
    p = isolated(params)
    m = Model(p)
    temps = np.full(len(NODES), 300.0)
    for i, name in enumerate(COOLANT):
        temps[NODE_INDEX[name]] = 300.0 + 10.0 * i
    state = State.from_temps(temps, 300.0, 1.0)  # thermostat held open: the radiator path is free
    off, info = m.step(state, engine_off(), 1.0)
    assert info.mdot_coolant_kg_s == 0.0 and info.mdot_radiator_kg_s == 0.0
    assert np.array_equal(off.temps_K, temps), "with no flow nothing may move between volumes"
    running = Inputs(2000 * RPM, 0.0, 0.0, AMBIENT_K, True)
    on, info = m.step(state, running, 1.0)
    assert info.mdot_coolant_kg_s > 0.5
    assert abs(on.temps_K[ENGINE_OUTLET] - temps[ENGINE_OUTLET]) > 0.1, "flow must mix the volumes"


def test_mechanical_pump_follows_speed_and_electric_pump_its_duty(params: ThermalParams) -> None:
    m = Model(params)
    s = State.uniform(AMBIENT_K)
    flows = [
        m.step(s, Inputs(n * RPM, 2e5, 0.0, AMBIENT_K, True), 0.1)[1].mdot_coolant_kg_s
        for n in (1000, 2000)
    ]
    assert flows[1] == pytest.approx(2 * flows[0], rel=1e-9)
    electric = Model(
        dataclasses.replace(params, pump=dataclasses.replace(params.pump, kind="electric"))
    )
    half = electric.step(s, Inputs(0.0, 0.0, 0.0, AMBIENT_K, False, coolant_pump_duty=0.5), 0.1)[1]
    none = electric.step(
        s, Inputs(2000 * RPM, 2e5, 0.0, AMBIENT_K, True, coolant_pump_duty=0.0), 0.1
    )[1]
    assert half.mdot_coolant_kg_s == pytest.approx(
        0.5 * params.pump.max_flow_m3_s * params.coolant.density_kg_m3
    )
    assert none.mdot_coolant_kg_s == 0.0


def test_thermostat_opens_on_the_heating_curve_and_closes_on_the_cooling_curve(
    params: ThermalParams,
) -> None:
    th = params.thermostat
    pellet, opening = 350.0, 0.0
    rising = np.arange(350.0, 385.0, 0.05)
    up = []
    for t in rising:
        pellet, opening = thermostat_step(pellet, opening, float(t), 1.0, th)
        up.append((pellet, opening))
    pellets = np.array([u[0] for u in up])
    assert np.all(pellets[1:] < rising[1:]), "the pellet lags the coolant while it heats"
    on_heating = np.interp(pellets, th.heating_temps_K, th.heating_opening)
    assert np.allclose([u[1] for u in up], on_heating), "opening follows the heating curve"
    down = []
    for t in rising[::-1]:
        pellet, opening = thermostat_step(pellet, opening, float(t), 1.0, th)
        down.append((pellet, opening))
    pellets_d = np.array([d[0] for d in down])
    openings_d = np.array([d[1] for d in down])
    on_cooling = np.interp(pellets_d, th.cooling_temps_K, th.cooling_opening)
    assert np.all(openings_d <= on_cooling + 1e-12)
    closing = np.flatnonzero(np.diff(openings_d) < 0)
    assert closing.size > 0
    assert np.allclose(openings_d[closing + 1], on_cooling[closing + 1]), (
        "closes along the cooling curve"
    )
    # Hysteresis: at the same pellet temperature the thermostat is more open on the way down.
    t_mid = float(np.interp(0.5, th.heating_opening, th.heating_temps_K))
    i_up = int(np.argmin(abs(pellets - t_mid)))
    i_down = int(np.argmin(abs(pellets_d - t_mid)))
    assert openings_d[i_down] > up[i_up][1] + 0.2


def test_fan_switch_has_hysteresis(params: ThermalParams) -> None:
    m = Model(params)
    fan = params.fan
    mid = 0.5 * (fan.switch_on_K + fan.switch_off_K)
    temps = np.full(len(NODES), fan.switch_on_K + 0.5)
    hot = State.from_temps(temps, 360.0, 0.5)
    _, info = m.step(hot, engine_off(), 0.1)
    assert info.fan_duty == 1.0
    temps[ENGINE_OUTLET] = mid
    between_on = State.from_temps(temps, 360.0, 0.5, fan_on=True)
    between_off = State.from_temps(temps, 360.0, 0.5, fan_on=False)
    assert m.step(between_on, engine_off(), 0.1)[1].fan_duty == 1.0
    assert m.step(between_off, engine_off(), 0.1)[1].fan_duty == 0.0


def test_energy_balance_closes_to_round_off_at_any_step(model: Model) -> None:
    rng = np.random.default_rng(7)
    state = State.uniform(AMBIENT_K)
    heat_in = rejected = stored = 0.0
    for dt in (0.05, 0.1, 0.5, 2.0, 10.0):  # 10 s forces squarings
        for _ in range(200):
            inputs = Inputs(
                float(rng.uniform(800, 4000)) * RPM,
                float(rng.uniform(-1e5, 18e5)),
                float(rng.uniform(0, 40)),
                AMBIENT_K,
                True,
            )
            state, info = model.step(state, inputs, dt)
            heat_in += info.heat_in_J
            rejected += info.rejected_J
            stored += info.stored_J
    direct = model.stored_energy_J(state, AMBIENT_K)
    # Round-off only: the sums are ~1e8 J, double precision gives ~1e-8 relative per step.
    assert stored == pytest.approx(direct, rel=1e-9)
    assert abs(heat_in - rejected - stored) < 1e-9 * heat_in


@settings(max_examples=40, deadline=None)
@given(
    speed_rpm=st.floats(0, 4500),
    bmep_bar=st.floats(-2, 19),
    vehicle_kmh=st.floats(0, 200),
    ambient_degC=st.floats(-30, 45),
    initial_above=st.floats(0, 80),
    dt_s=st.sampled_from([0.01, 0.1, 0.5, 2.0, 10.0, 60.0]),
    running=st.booleans(),
    fan=st.one_of(st.none(), st.floats(0, 1)),
)
def test_temperatures_stay_between_ambient_and_the_gas_temperature(
    model: Model,
    speed_rpm: float,
    bmep_bar: float,
    vehicle_kmh: float,
    ambient_degC: float,
    initial_above: float,
    dt_s: float,
    running: bool,
    fan: float | None,
) -> None:
    ambient = ambient_degC + 273.15
    start = ambient + initial_above
    state = State.uniform(start)
    inputs = Inputs(speed_rpm * RPM, bmep_bar * 1e5, vehicle_kmh / 3.6, ambient, running, None, fan)
    hottest = max(start, model.params.heat_input.gas_temperature_K)
    # Round-off of up to 6000 propagator steps accumulates to ~1e-9 K at 300 K (a few 1e4
    # ulp): 1e-6 K is above it and far below what a non-positive or unstable step gives (K).
    tol_K = 1e-6
    for _ in range(max(1, round(600.0 / dt_s / 10))):
        state, _ = model.step(state, inputs, dt_s)
        t = state.temps_K
        assert np.all(np.isfinite(t))
        assert t.min() >= ambient - tol_K, "no node may fall below the coldest boundary"
        assert t.max() <= hottest + tol_K, "no node may exceed the hottest boundary"


@settings(max_examples=25, deadline=None)
@given(bmep_bar=st.floats(0, 16), extra_bar=st.floats(0.5, 3), speed_rpm=st.floats(1000, 4000))
def test_more_load_never_gives_a_cooler_engine(
    model: Model, bmep_bar: float, extra_bar: float, speed_rpm: float
) -> None:
    # During warm-up (thermostat closed) every node is monotonic in the heat input; once the
    # thermostat regulates, the coolant is held near its set point and need not be.
    low = high = State.uniform(AMBIENT_K)
    for _ in range(60):
        low, _ = model.step(
            low, Inputs(speed_rpm * RPM, bmep_bar * 1e5, 15.0, AMBIENT_K, True), 1.0
        )
        high, _ = model.step(
            high, Inputs(speed_rpm * RPM, (bmep_bar + extra_bar) * 1e5, 15.0, AMBIENT_K, True), 1.0
        )
    assert high.opening == 0.0
    assert high.temps_K[VALVE_BRIDGE] > low.temps_K[VALVE_BRIDGE]
    assert np.all(high.temps_K >= low.temps_K - 1e-9)


def test_valve_bridge_in_steady_state_at_rated_power_is_plausible(model: Model) -> None:
    rated = Inputs(3750 * RPM, 18.9e5, 160 / 3.6, AMBIENT_K, True)
    state = run(model, State.uniform(AMBIENT_K), rated, 2.0, 3600.0)
    # Thesis-class diesel at rated power: valve bridge about 230-320 degC.
    assert 230.0 <= state.temps_K[VALVE_BRIDGE] - 273.15 <= 320.0
    assert 85.0 <= state.temps_K[ENGINE_OUTLET] - 273.15 <= 110.0, "regulated by the thermostat"
    assert state.opening > 0.2


def test_stagnant_coolant_heats_up_after_a_hot_shutdown(model: Model) -> None:
    """Heat soak: with the pump standing the head jacket warms from the hot metal around it."""
    hot = run(
        model,
        State.uniform(AMBIENT_K),
        Inputs(3000 * RPM, 12e5, 120 / 3.6, AMBIENT_K, True),
        2.0,
        1800.0,
    )
    soaked = run(model, hot, engine_off(), 1.0, 120.0)
    assert soaked.temps_K[HEAD_JACKET] > hot.temps_K[HEAD_JACKET] + 2.0
    assert soaked.temps_K[HEAD_JACKET] > soaked.temps_K[BYPASS]
    assert soaked.temps_K[RADIATOR] < hot.temps_K[RADIATOR] + 0.5
