"""Property: no output is published with qualifier 0 while an input it depends on is invalid.

Every published temperature depends on every input (the engine operating point, vehicle speed,
ambient, the coolant circuit and, through the observer, the coolant sensor). Hypothesis draws
schedules of faults per input message (muted, corrupted CRC, a value out of its physical range,
EngineRunning contradicting the engine speed); an independent oracle in this test says when an
input is invalid: its message has not delivered a usable frame for longer than its timeout, or
its latest usable frame carried an out-of-range or contradictory value.
"""

from __future__ import annotations

from dataclasses import dataclass

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sv_rig import NOMINAL

from vtms_ecu.canio.codec import make_encoder
from vtms_ecu.canio.dbc import INPUT_MESSAGES, load_database
from vtms_ecu.canio.faults import Qualifier
from vtms_ecu.model.network import State
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.vehicle import load_vehicle

MS = 1_000_000
BASE_NS = 10 * MS
TIMEOUT_CYCLES = 10

#: A value of each message outside its physical range (inside the DBC's, so it encodes).
BAD_VALUE = {
    "EngineData": ("EngineSpeed", 12000.0),
    "VehicleData": ("AmbientTemp", 80.0),
    "CoolantData": ("CoolantTempEngineOut", 160.0),
}
STATES = ("ok", "mute", "corrupt", "bad_value", "contradiction")


@dataclass(frozen=True)
class Segment:
    duration_ms: int
    states: dict[str, str]


segments = st.lists(
    st.builds(
        Segment,
        st.integers(50, 2500).map(lambda ms: ms - ms % 10),
        st.fixed_dictionaries({m: st.sampled_from(STATES) for m in INPUT_MESSAGES}),
    ),
    min_size=1,
    max_size=6,
)


@pytest.fixture(scope="module")
def parts():
    db = load_database()
    vehicle = load_vehicle()
    return db, vehicle


@settings(
    max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(schedule=segments)
def test_no_valid_qualifier_while_an_input_is_invalid(parts, schedule: list[Segment]) -> None:
    db, vehicle = parts
    core = ServiceCore(db, vehicle)
    core.restore(State.uniform(273.15 + 88.0))
    encoders = {name: make_encoder(db, name) for name in INPUT_MESSAGES}
    cycles = {name: int(db.get_message_by_name(name).cycle_time) * MS for name in INPUT_MESSAGES}
    last_good = dict.fromkeys(INPUT_MESSAGES, -(10**12))  # never delivered before
    bad = dict.fromkeys(INPUT_MESSAGES, False)
    t = 0
    plan = [Segment(1500, dict.fromkeys(INPUT_MESSAGES, "ok")), *schedule]
    for segment in plan:
        end = t + segment.duration_ms * MS
        while t < end:
            t += BASE_NS
            for name, cycle in cycles.items():
                state = segment.states[name]
                if t % cycle or state == "mute":
                    continue
                values = dict(NOMINAL[name])
                if name == "CoolantData":
                    values["CoolantTempEngineOut"] = 88.0
                if state == "bad_value":
                    signal, value = BAD_VALUE[name]
                    values[signal] = value
                if state == "contradiction" and name == "EngineData":
                    values["EngineRunning"] = 0
                data = bytearray(encoders[name].encode(values))
                if state == "corrupt":
                    data[0] ^= 0x5A
                else:
                    last_good[name] = t
                    bad[name] = state == "bad_value" or (
                        state == "contradiction" and name == "EngineData"
                    )
                core.on_data(encoders[name].frame_id, bytes(data), t)
            if t % core.period_ns == 0:
                core.tick(t)
                invalid = [
                    name
                    for name in INPUT_MESSAGES
                    if t - last_good[name] > TIMEOUT_CYCLES * cycles[name] or bad[name]
                ]
                q = core.status().qualifiers
                published = (q.stagnant_coolant, q.valve_bridge, q.coolant_engine_out_model)
                if invalid:
                    assert Qualifier.VALID not in published, (t, invalid, published)
