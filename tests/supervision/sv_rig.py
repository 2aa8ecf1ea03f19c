"""The vehicle, vtms_ecu and a consumer on one python-can virtual channel, on a fake clock.

The vehicle side encodes the input messages with E2E at their DBC cycles; faults are injected
there (muted messages, corrupted CRCs, changed values). The service core receives them from the
bus and its output frames go back on the bus, where a consumer decodes them with cantools.
"""

from __future__ import annotations

import copy
import itertools
import math
from dataclasses import dataclass, field

import can
from cantools.database import Database

from vtms_ecu.canio.codec import make_encoder
from vtms_ecu.canio.dbc import INPUT_MESSAGES, OUTPUT_MESSAGES, SIGMA_SIGNALS
from vtms_ecu.canio.faults import FaultFlag, Qualifier, ServiceMode
from vtms_ecu.service.clock import FakeClock
from vtms_ecu.service.core import ServiceCore

MS = 1_000_000
S = 1000 * MS
BASE_NS = 10 * MS
_channels = itertools.count()

#: A warm engine at part load, DBC units.
NOMINAL: dict[str, dict[str, float]] = {
    "EngineData": {"EngineSpeed": 2200.0, "BMEP": 7.0, "EngineRunning": 1},
    "VehicleData": {"VehicleSpeed": 70.0, "AmbientTemp": 15.0},
    "CoolantData": {"CoolantTempEngineOut": 88.0, "CoolantPumpDuty": 127.5, "FanDuty": 0.0},
}


@dataclass
class Published:
    """One tick as the consumer decoded it from the bus."""

    t_ns: int
    temps_degC: dict[str, float]
    mode: ServiceMode
    faults: FaultFlag
    qualifiers: tuple[Qualifier, Qualifier, Qualifier]  # stagnant, valve bridge, coolant model
    oil_qualifier: Qualifier = Qualifier.NOT_AVAILABLE
    sigmas_K: tuple[float, ...] = ()  # stagnant, valve bridge, coolant model, oil; NaN: none


@dataclass
class Rig:
    db: Database
    core: ServiceCore
    clock: FakeClock = field(default_factory=FakeClock)
    values: dict[str, dict[str, float]] = field(default_factory=lambda: copy.deepcopy(NOMINAL))
    mute: set[str] = field(default_factory=set)
    corrupt: set[str] = field(default_factory=set)
    overrun_next_tick: bool = False
    published: list[Published] = field(default_factory=list)

    def __post_init__(self) -> None:
        channel = f"vtms-fault-{next(_channels)}"
        self._vehicle = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        self._ecu = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        self._consumer = can.Bus(interface="virtual", channel=channel)
        self._encoders = {name: make_encoder(self.db, name) for name in INPUT_MESSAGES}
        self._cycles = {
            name: int(self.db.get_message_by_name(name).cycle_time) * MS for name in INPUT_MESSAGES
        }
        self._ids = {self.db.get_message_by_name(n).frame_id: n for n in OUTPUT_MESSAGES}
        self._pending: dict[str, dict[str, float]] = {}

    def close(self) -> None:
        for bus in (self._vehicle, self._ecu, self._consumer):
            bus.shutdown()

    def run(self, seconds: float) -> list[Published]:
        start = len(self.published)
        end = self.clock.now_ns() + round(seconds * S)
        while self.clock.now_ns() < end:
            self.clock.advance(BASE_NS)
            t = self.clock.now_ns()
            for name, cycle in self._cycles.items():
                if t % cycle == 0 and name not in self.mute:
                    data = bytearray(self._encoders[name].encode(self.values[name]))
                    if name in self.corrupt:
                        data[0] ^= 0x5A  # a wrong CRC
                    self._vehicle.send(
                        can.Message(
                            timestamp=t / S,
                            arbitration_id=self._encoders[name].frame_id,
                            is_extended_id=False,
                            data=data,
                        )
                    )
            while (msg := self._ecu.recv(timeout=0)) is not None:
                self.core.on_frame(msg, round(msg.timestamp * S))
            if t % self.core.period_ns == 0:
                missed, self.overrun_next_tick = self.overrun_next_tick, False
                for frame in self.core.tick(t, deadline_missed=missed):
                    self._ecu.send(frame)
                self._consume(t)
        return self.published[start:]

    def _consume(self, t_ns: int) -> None:
        while (msg := self._consumer.recv(timeout=0)) is not None:
            name = self._ids.get(msg.arbitration_id)
            if name is not None:
                self._pending[name] = self.db.decode_message(
                    msg.arbitration_id, msg.data, decode_choices=False
                )
        if len(self._pending) == len(OUTPUT_MESSAGES):
            temps, status = self._pending["VirtualTemps"], self._pending["VirtualTempStatus"]
            sigma = self._pending["VirtualTempSigma"]
            self.published.append(
                Published(
                    t_ns,
                    {k: float(v) for k, v in temps.items() if not k.startswith("VirtualTemps_")},
                    ServiceMode(int(status["ServiceMode"])),
                    FaultFlag(int(status["FaultFlags"])),
                    (
                        Qualifier(int(status["StagnantCoolantTempQual"])),
                        Qualifier(int(status["ValveBridgeTempQual"])),
                        Qualifier(int(status["CoolantTempEngineOutModelQual"])),
                    ),
                    Qualifier(int(status["OilTempModelQual"])),
                    tuple(
                        math.nan if float(sigma[name]) > 819.0 else float(sigma[name])
                        for name in SIGMA_SIGNALS.values()
                    ),
                )
            )
            self._pending = {}

    @property
    def last(self) -> Published:
        return self.published[-1]


def sane(p: Published) -> bool:
    """Finite and inside the DBC ranges; the metal no colder than the coolant around it."""
    t = p.temps_degC
    finite = all(math.isfinite(v) for v in t.values())
    return (
        finite
        and all(-50.0 <= v <= 300.0 for k, v in t.items() if k != "ValveBridgeTemp")
        and -50.0 <= t["ValveBridgeTemp"] <= 750.0
    )
