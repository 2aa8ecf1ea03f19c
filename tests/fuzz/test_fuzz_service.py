"""Fuzzing the service's frame input: any ID, payload, length, flags and time order through
``on_data`` and ``tick`` never raises, and every published temperature is finite and inside
its DBC range (a frame the core cannot use is counted, not believed)."""

from __future__ import annotations

import math

import pytest
from fuzz_profile import fuzz
from hypothesis import given
from hypothesis import strategies as st

from vtms_ecu.canio.codec import make_encoder
from vtms_ecu.canio.dbc import load_database
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.vehicle import load_vehicle

MS = 1_000_000


@pytest.fixture(scope="module")
def parts():
    return load_database(), load_vehicle()


INPUTS = ("EngineData", "VehicleData", "CoolantData")
RAW = st.tuples(
    st.one_of(st.sampled_from([0x100, 0x110, 0x120]), st.integers(0, 0x1FFFFFFF)),
    st.binary(max_size=64),
)
# A valid frame (counter and CRC right) of an input message, its signals anywhere in the DBC
# range: the physics and the supervision see extremes, not only rejected noise.
VALID = st.tuples(st.sampled_from(INPUTS), st.lists(st.floats(0, 1), min_size=3, max_size=3))
FRAME = st.tuples(
    st.one_of(RAW, VALID),
    st.integers(0, 300 * MS),  # time step to this frame
    st.booleans(),  # extended
    st.booleans(),  # FD
)


def _valid(encoders, db, name, fractions):
    message = db.get_message_by_name(name)
    encoder = encoders[name]
    values = {}
    for signal_name, f in zip(encoder.signal_names, fractions * 2, strict=False):
        s = message.get_signal_by_name(signal_name)
        values[signal_name] = s.minimum + round(f * (s.maximum - s.minimum) / s.scale) * s.scale
    return encoder.frame_id, encoder.encode(values)


@fuzz(60)
@given(frames=st.lists(FRAME, max_size=120))
def test_arbitrary_frames_never_raise_and_outputs_stay_in_range(parts, frames):
    db, vehicle = parts
    core = ServiceCore(db, vehicle)
    encoders = {name: make_encoder(db, name) for name in INPUTS}
    temps = db.get_message_by_name("VirtualTemps")
    ranges = {s.name: (s.minimum, s.maximum) for s in temps.signals}
    t = 0
    next_tick = 0
    for what, dt, ext, fd in frames:
        if isinstance(what[0], str):
            frame_id, data = _valid(encoders, db, *what)
        else:
            frame_id, data = what
        t += dt
        while next_tick <= t:
            for msg in core.tick(next_tick):
                if msg.arbitration_id == temps.frame_id:
                    for name, value in temps.decode(msg.data, decode_choices=False).items():
                        lo, hi = ranges[name]
                        assert math.isfinite(value) and lo <= value <= hi
            next_tick += core.period_ns
        core.on_data(frame_id, data, t, ext, fd)
    c = core.counters()
    assert c["rx.total"] == len(frames)
    assert c["rx.used"] + c["rx.rejected"] + c["rx.not_input"] == c["rx.total"]
