"""Arbitration between model and coolant sensor, through the service core on a virtual bus
with a fake clock: a wrong coolant reading (a drop, a slow drift, a stuck value, an offset of
+-10 K) is the suspect, not the model; no valve bridge below the coolant and no value beyond
its published band is ever Valid; the genuine cases still reach Valid.

The warm cases run at a highway point (120 km/h, coolant 90 degC, thermostat regulating) and
compare with a twin that gets a healthy sensor (the same service, the same inputs): the "truth"
here is what the service publishes with a good sensor, the band the published 3 sigma.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable

import pytest
from sv_rig import NOMINAL, Published, Rig

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.canio.faults import FaultFlag, Qualifier, ServiceMode
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.supervision.arbitration import ArbitrationParams, SensorArbiter, StateChecks
from vtms_ecu.supervision.arbitration import StateFacts as Facts
from vtms_ecu.vehicle import Vehicle, load_vehicle

F = FaultFlag
Q = Qualifier
S = 1_000_000_000
HIGHWAY = {
    "EngineData": {"EngineSpeed": 2600.0, "BMEP": 9.0, "EngineRunning": 1},
    "VehicleData": {"VehicleSpeed": 120.0, "AmbientTemp": 20.0},
    "CoolantData": {"CoolantTempEngineOut": 90.0, "CoolantPumpDuty": 127.5, "FanDuty": 0.0},
}
TRUE_COOLANT_DEGC = 90.0
WARM_UP_S = 60.0  # the start's uncertainty of an engine found running is gone by ~25 s
FAULT_S = 150.0
DRIFT_S = 260.0  # 3 K/min: 10 K below the open-loop reference after ~200 s, then debounce
#: Outputs in VirtualTemps order of the qualifiers: stagnant, valve bridge, coolant model.
OUTPUTS = ("StagnantCoolantTemp", "ValveBridgeTemp", "CoolantTempEngineOutModel")
DBC_RESOLUTION_K = 0.1  # each published temperature and sigma is rounded to it


@pytest.fixture(scope="module")
def db():
    return load_database()


@pytest.fixture(scope="module")
def vehicle() -> Vehicle:
    """Sigma limits ~25 % above the uncalibrated file's own sigma at this highway point (2.9,
    53, 4.8 K; the idea of tests/service/test_start_orders.py): the healthy service reaches
    Valid, so that a wrong Valid could be seen at all."""
    v = load_vehicle()
    limits = {"stagnant_coolant": 3.6, "valve_bridge": 66.0, "coolant_engine_out_model": 6.0}
    u = dataclasses.replace(v.uncertainty, limits_K={**v.uncertainty.limits_K, **limits})
    return dataclasses.replace(v, uncertainty=u)


def _rig(db, vehicle, values=HIGHWAY) -> Rig:
    return Rig(db, ServiceCore(db, vehicle), values=copy.deepcopy(values))


def _drive(rig: Rig, seconds: float, sensor: Callable[[float], float] | None = None):
    """Run second by second; ``sensor(t_s)`` sets the coolant reading [degC] (t from now)."""
    out: list[Published] = []
    for k in range(round(seconds)):
        if sensor is not None:
            rig.values["CoolantData"]["CoolantTempEngineOut"] = round(sensor(float(k)), 1)
        out += rig.run(1.0)
    return out


@pytest.fixture(scope="module")
def twin(db, vehicle):
    """The healthy service: warm-up and the longest fault window with a good sensor."""
    rig = _rig(db, vehicle)
    try:
        _drive(rig, WARM_UP_S)
        yield {p.t_ns: p for p in _drive(rig, DRIFT_S)}
    finally:
        rig.close()


def _check(published: list[Published], twin: dict[int, Published]) -> None:
    """Nothing impossible is Valid: the valve bridge below the coolant (the true 90 degC or the
    published head coolant), or an output beyond 3 published sigma of the healthy twin."""
    for p in published:
        t = p.temps_degC
        if p.qualifiers[1] is Q.VALID:
            assert t["ValveBridgeTemp"] >= t["StagnantCoolantTemp"], p
            assert t["ValveBridgeTemp"] >= TRUE_COOLANT_DEGC, p
        if p.qualifiers[2] is Q.VALID:
            band = 3.0 * p.sigmas_K[2] + DBC_RESOLUTION_K
            assert abs(t["CoolantTempEngineOutModel"] - TRUE_COOLANT_DEGC) <= band, p
        good = twin[p.t_ns]
        for i, name in enumerate(OUTPUTS):
            if p.qualifiers[i] is Q.VALID:
                band = 3.0 * p.sigmas_K[i] + 2 * DBC_RESOLUTION_K
                assert abs(t[name] - good.temps_degC[name]) <= band, (name, p, good)


def test_the_healthy_twin_is_valid_and_consistent(twin) -> None:
    # The normal drive: every output Valid, no arbitration or state fault, the valve bridge
    # far above its coolant (so that the checks below can fail).
    published = list(twin.values())
    assert all(p.mode is ServiceMode.NORMAL and p.faults == F(0) for p in published)
    assert all(p.qualifiers == (Q.VALID, Q.VALID, Q.VALID) for p in published)
    assert min(p.temps_degC["ValveBridgeTemp"] for p in published) > TRUE_COOLANT_DEGC + 50.0


@pytest.mark.parametrize(
    ("name", "sensor", "seconds", "bit"),
    [
        ("drop to 30 degC", lambda t: 30.0, FAULT_S, F.COOLANT_SENSOR_IRRATIONAL),
        ("offset +10 K", lambda t: 100.0, FAULT_S, F.COOLANT_SENSOR_IRRATIONAL),
        ("offset -10 K", lambda t: 80.0, FAULT_S, F.COOLANT_SENSOR_IRRATIONAL),
        ("drift -3 K/min", lambda t: 90.0 - 0.05 * t, DRIFT_S, F.COOLANT_SENSOR_IRRATIONAL),
    ],
)
def test_a_wrong_coolant_reading_is_the_suspect(db, vehicle, twin, name, sensor, seconds, bit):
    rig = _rig(db, vehicle)
    try:
        _drive(rig, WARM_UP_S)
        assert rig.last.qualifiers == (Q.VALID, Q.VALID, Q.VALID)
        during = _drive(rig, seconds, sensor)
        _check(during, twin)
        flagged = [p for p in during if p.faults & bit]
        assert flagged, name
        late = during[during.index(flagged[0]) :]
        # Once the suspect, it stays one while it reads wrong; the model's engine-out is the
        # substitute and it holds the warm engine's level (the model runs without the sensor).
        assert all(p.faults & bit for p in late), name
        assert {p.qualifiers[2] for p in late} == {Q.SUBSTITUTE}
        assert all(
            abs(p.temps_degC["CoolantTempEngineOutModel"] - TRUE_COOLANT_DEGC) < 5.0 for p in late
        )
        assert rig.core.counters()["model.reinit"] == 0  # never re-initialised from it
    finally:
        rig.close()


def test_a_coolant_stuck_while_the_engine_warms_is_caught(db, vehicle) -> None:
    # A soaked engine driven away at 120 km/h; the sensor keeps its first reading (20 degC).
    # The observer alone would pull the metal below that coolant (the valve bridge reached
    # -17 degC within a minute); the state checks flag the state and nothing is Valid that
    # puts the valve bridge below its coolant.
    values = copy.deepcopy(HIGHWAY)
    values["CoolantData"]["CoolantTempEngineOut"] = 20.0
    rig = _rig(db, vehicle, values)
    try:
        published = _drive(rig, 120.0)
        for p in published:
            t = p.temps_degC
            if p.qualifiers[1] is Q.VALID:
                assert t["ValveBridgeTemp"] >= max(t["StagnantCoolantTemp"], 20.0), p
        seen = F(0)
        for p in published:
            seen |= p.faults
        assert seen & (F.METAL_BELOW_COOLANT | F.VALVE_BRIDGE_BELOW_COOLANT)
    finally:
        rig.close()


def test_a_cold_start_at_idle_reaches_valid(db, vehicle) -> None:
    # A genuine cold start: 20 degC, idle, the sensor warming as the fuel's heat allows (the
    # network open loop warms the engine-out by ~0.067 K/s at this point; 0.06 K/s here).
    values = copy.deepcopy(NOMINAL)
    values["EngineData"] = {"EngineSpeed": 800.0, "BMEP": 0.5, "EngineRunning": 1}
    values["VehicleData"] = {"VehicleSpeed": 0.0, "AmbientTemp": 20.0}
    rig = _rig(db, vehicle, values)
    try:
        published = _drive(rig, 90.0, lambda t: 20.0 + 0.06 * t)
        assert not any(p.faults for p in published[-300:]), {p.faults for p in published}
        assert published[-1].qualifiers == (Q.VALID, Q.VALID, Q.VALID)
    finally:
        rig.close()


# --- the rules one by one ----------------------------------------------------------------------

P = ArbitrationParams()


def _arbiter_after_jump(level_K: float, model_K: float = 363.15) -> SensorArbiter:
    a = SensorArbiter(P)
    a.update(0, None, True, model_K, None, True, 100.0, 293.15)  # during the rate hold
    a.update(S, level_K, False, model_K, None, True, 100.0, 293.15)  # the hold has ended
    return a


def test_after_a_jump_the_new_level_must_agree_with_the_model() -> None:
    assert _arbiter_after_jump(303.15).suspect  # 30 degC against a model at 90
    assert not _arbiter_after_jump(363.15 + 0.9 * P.rejoin_K).suspect  # a glitch, back again


def test_colder_than_the_reference_for_the_debounce() -> None:
    a = SensorArbiter(P)
    cold = 363.15 - P.cold_limit_K - 0.5
    for k in range(round(P.cold_debounce_s) + 1):
        status = a.update(k * S, cold, False, cold, 363.15, True, 100.0, 293.15)
    assert status.raised and a.suspect
    b = SensorArbiter(P)  # the same reading with no fuel burning: nothing contradicts it
    for k in range(round(P.cold_debounce_s) + 1):
        b.update(k * S, cold, False, cold, 363.15, False, 100.0, 293.15)
    assert not b.suspect


def test_believe_only_what_the_physics_allows() -> None:
    a = SensorArbiter(P)
    assert a.believe(373.15, 363.15, 363.15, True)[0]  # hotter: errs hot
    assert a.believe(303.15, 363.15, 363.15, False)[0]  # engine off: a soak, a block heater
    assert a.believe(353.15, 373.15, 355.15, True)[0]  # the reference agrees with the sensor
    believed, why = a.believe(303.15, 363.15, 363.15, True)
    assert not believed and "suspect" in why


def test_state_checks_each_their_own_bit() -> None:
    checks = StateChecks(P)
    good = Facts(valve_bridge_K=450.0, head_coolant_K=363.0, metal_lead_min_K=5.0, temp_min_K=300.0)
    assert checks.faults(good, True, 1000.0, 293.15) == F(0)
    vb = dataclasses.replace(good, valve_bridge_K=363.0 - P.metal_margin_K - 0.1)
    assert checks.faults(vb, True, 1000.0, 293.15) == F.VALVE_BRIDGE_BELOW_COOLANT
    metal = dataclasses.replace(good, metal_lead_min_K=-P.metal_margin_K - 0.1)
    assert checks.faults(metal, True, 1000.0, 293.15) == F.METAL_BELOW_COOLANT
    cold = dataclasses.replace(good, temp_min_K=293.15 - P.ambient_margin_K - 0.1)
    assert checks.faults(cold, True, 1000.0, 293.15) == F.NODE_BELOW_AMBIENT
    assert checks.faults(cold, True, P.warm_fuel_s - 1.0, 293.15) == F(0)  # a soak remnant
    assert checks.faults(vb, False, 1000.0, 293.15) == F(0)  # no fuel: nothing heats it
    # Just restarted: the heat flowed back into the metal while the engine stood.
    assert checks.faults(metal, True, 1000.0, 293.15, burn_s=P.metal_settle_s - 1.0) == F(0)
