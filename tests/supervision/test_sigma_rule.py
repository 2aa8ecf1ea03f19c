"""The uncertainty rule: sigma within the limit may be Valid, above it (or none) at least
Degraded; one output at a time, in the supervisor and through the service core on the bus."""

from __future__ import annotations

import dataclasses
import math

import pytest
from sv_harness import Harness, make_supervisor
from sv_rig import Rig

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.canio.faults import FaultFlag, Qualifier, ServiceMode
from vtms_ecu.model.uncertainty import OUTPUTS
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.supervision.sigma import NOT_AVAILABLE, OutputSigmas, SigmaRule
from vtms_ecu.supervision.verdicts import Qualifiers
from vtms_ecu.vehicle import load_vehicle

Q = Qualifier
LIMITS = OutputSigmas(2.5, 10.0, 1.5, 4.0)


def test_outputs_are_named_alike_everywhere():
    assert OutputSigmas._fields == tuple(f.name for f in dataclasses.fields(Qualifiers))
    assert OutputSigmas._fields == OUTPUTS  # the vehicle file's [uncertainty] names


@pytest.mark.parametrize(
    ("base", "sigma", "expected"),
    [
        (Q.VALID, 9.99, Q.VALID),
        (Q.VALID, 10.0, Q.VALID),  # at the limit: within it
        (Q.VALID, 10.01, Q.DEGRADED),
        (Q.VALID, math.nan, Q.DEGRADED),  # no sigma is never within
        (Q.DEGRADED, 0.1, Q.DEGRADED),  # the mode's worse qualifier stays
        (Q.SUBSTITUTE, 50.0, Q.SUBSTITUTE),
        (Q.NOT_AVAILABLE, math.nan, Q.NOT_AVAILABLE),
    ],
)
def test_one_output(base, sigma, expected):
    assert SigmaRule(LIMITS).qualifier(base, sigma, 10.0) is expected


def test_the_rule_over_every_output_and_without_a_sigma():
    rule = SigmaRule.from_limits(load_vehicle().uncertainty.limits_K)
    valid = (Q.VALID,) * 4
    got = rule.qualifiers(valid, OutputSigmas(0.5, 12.0, 0.4, 4.0))
    assert got == Qualifiers(Q.VALID, Q.DEGRADED, Q.VALID, Q.VALID)
    assert rule.within(OutputSigmas(0.5, 12.0, 0.4, 4.0)) == (True, False, True, True)
    assert rule.qualifiers(valid, None) == Qualifiers.all(Q.DEGRADED)
    assert rule.qualifiers(valid, NOT_AVAILABLE) == Qualifiers.all(Q.DEGRADED)


def test_supervisor_degrades_the_output_whose_sigma_is_above_its_limit():
    h = Harness(make_supervisor(SigmaRule(LIMITS)), model_K=358.15)
    h.sigma_K = OutputSigmas(1.0, 3.0, 0.5, 2.0)
    h.run(3.0)
    assert h.last.mode is ServiceMode.NORMAL
    assert h.last.qualifiers == Qualifiers.all(Q.VALID)
    h.sigma_K = OutputSigmas(1.0, 30.0, 0.5, 2.0)
    h.run(0.1)  # at once: the sigma is data of this very step
    assert h.last.mode is ServiceMode.NORMAL and h.last.faults == FaultFlag(0)
    assert h.last.qualifiers == Qualifiers(Q.VALID, Q.DEGRADED, Q.VALID, Q.VALID)
    h.sigma_K = None  # a step that reports none: not earned
    h.run(0.1)
    assert h.last.qualifiers == Qualifiers.all(Q.DEGRADED)


def test_without_a_rule_the_qualifiers_follow_the_mode():
    h = Harness(make_supervisor(), model_K=358.15)
    h.run(3.0)
    assert h.last.qualifiers == Qualifiers.all(Q.VALID)


# --- through the service core, on the virtual bus with a fake clock --------------------------


@pytest.fixture(scope="module")
def db():
    return load_database()


def _rig(db, valve_bridge_limit_K: float) -> Rig:
    vehicle = load_vehicle()
    limits = {**vehicle.uncertainty.limits_K, "valve_bridge": valve_bridge_limit_K}
    vehicle = dataclasses.replace(
        vehicle, uncertainty=dataclasses.replace(vehicle.uncertainty, limits_K=limits)
    )
    rig = Rig(db, ServiceCore(db, vehicle))
    rig.values["CoolantData"]["CoolantTempEngineOut"] = 15.0  # a soaked engine at 15 degC
    return rig


def test_a_sigma_above_the_limit_degrades_that_output_on_the_bus(db):
    tight, loose = _rig(db, 0.5), _rig(db, 50.0)
    try:
        for rig in (tight, loose):
            rig.run(5.0)
            assert rig.last.mode is ServiceMode.NORMAL and rig.last.faults == FaultFlag(0)
        published = tight.last.sigmas_K[1]
        assert 0.5 < published < 50.0  # the valve bridge's sigma a few seconds after start
        assert tight.last.qualifiers == (Q.VALID, Q.DEGRADED, Q.VALID)
        assert loose.last.qualifiers == (Q.VALID, Q.VALID, Q.VALID)
        # The sigma on the bus is the core's, to the DBC's 0.1 K.
        status = tight.core.status().sigmas_K
        assert published == pytest.approx(status.valve_bridge, abs=0.05)
        assert tight.last.sigmas_K[2] == pytest.approx(status.coolant_engine_out_model, abs=0.05)
    finally:
        tight.close()
        loose.close()


def test_open_loop_the_substitutes_sigma_grows_on_the_bus(db):
    rig = _rig(db, 10.0)
    try:
        rig.run(5.0)
        assert rig.last.qualifiers[2] is Q.VALID
        held = rig.last.sigmas_K[2]
        rig.mute.add("CoolantData")  # the sensor is gone: the model runs open loop
        during = rig.run(120.0)
        sigmas = [p.sigmas_K[2] for p in during]
        assert sigmas[-1] > 3 * held
        assert sigmas[-1] > sigmas[len(sigmas) // 2] > sigmas[20]
        # The substitute says what it is, and its sigma says how good.
        assert {p.qualifiers[2] for p in during[20:]} == {Q.SUBSTITUTE}
    finally:
        rig.close()
