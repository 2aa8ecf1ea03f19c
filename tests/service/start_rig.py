"""A vehicle and vtms_ecu meeting at start-up, on a python-can virtual channel and a fake clock.

The vehicle side sends every input message with E2E at its DBC cycle, each from its own start
time on (the ECUs of a vehicle wake at different moments), with values that can change at any
time, messages that can be muted and a transmitter that can freeze (repeat its last frame). The
service core (with a state file when asked) receives from the bus; a consumer decodes what the
core publishes with cantools.
"""

from __future__ import annotations

import copy
import itertools
from dataclasses import dataclass, field
from pathlib import Path

import can
from cantools.database import Database

from vtms_ecu.canio.codec import make_encoder
from vtms_ecu.canio.dbc import INPUT_MESSAGES
from vtms_ecu.canio.faults import FaultFlag, Qualifier, ServiceMode
from vtms_ecu.service.clock import FakeClock
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.service.persist import CorePersistence
from vtms_ecu.vehicle import Vehicle

MS = 1_000_000
S = 1000 * MS
BASE_NS = 10 * MS
#: The wall clock at the rig's time 0 (a state file is dated on it).
WALL0_NS = 1_765_000_000 * S
_channels = itertools.count()

#: A warm engine at a steady point with coolant flowing (mechanical pump), DBC units.
STEADY: dict[str, dict[str, float]] = {
    "EngineData": {"EngineSpeed": 2000.0, "BMEP": 8.0, "EngineRunning": 1},
    "VehicleData": {"VehicleSpeed": 80.0, "AmbientTemp": 20.0},
    "CoolantData": {"CoolantTempEngineOut": 88.0, "CoolantPumpDuty": 127.5, "FanDuty": 0.0},
}


@dataclass(frozen=True)
class Published:
    """One VirtualTempStatus (with the VirtualTemps of the same tick) as the consumer saw it."""

    t_s: float
    mode: ServiceMode
    faults: FaultFlag
    qualifiers: tuple[Qualifier, Qualifier, Qualifier]  # stagnant, valve bridge, coolant model
    temps_degC: dict[str, float]


@dataclass
class StartRig:
    db: Database
    vehicle: Vehicle
    #: Time [s] from which each message is sent (absent: from the start).
    send_from_s: dict[str, float] = field(default_factory=dict)
    state_file: Path | None = None
    wall0_ns: int = WALL0_NS
    values: dict[str, dict[str, float]] = field(default_factory=lambda: copy.deepcopy(STEADY))
    mute: set[str] = field(default_factory=set)
    frozen: set[str] = field(default_factory=set)
    published: list[Published] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.clock = FakeClock()
        self.core = ServiceCore(self.db, self.vehicle)
        self.persist: CorePersistence | None = None
        if self.state_file is not None:
            self.persist = CorePersistence(
                self.core,
                self.state_file,
                wall_ns=lambda: self.wall0_ns + self.clock.now_ns(),
                background=False,
            )
            self.persist.load()
        channel = f"vtms-start-{next(_channels)}"
        self._vehicle = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        self._ecu = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
        self._consumer = can.Bus(interface="virtual", channel=channel)
        self._encoders = {name: make_encoder(self.db, name) for name in INPUT_MESSAGES}
        self._cycles = {
            name: int(self.db.get_message_by_name(name).cycle_time) * MS for name in INPUT_MESSAGES
        }
        self._last_payload: dict[str, bytes] = {}
        self._ids = {
            self.db.get_message_by_name(n).frame_id: n
            for n in ("VirtualTemps", "VirtualTempStatus")
        }
        self._pending: dict[str, dict[str, float]] = {}

    def close(self) -> None:
        if self.persist is not None:
            self.persist.close()
        for bus in (self._vehicle, self._ecu, self._consumer):
            bus.shutdown()

    @property
    def t_s(self) -> float:
        return self.clock.now_ns() / S

    def run(self, seconds: float) -> list[Published]:
        start = len(self.published)
        end = self.clock.now_ns() + round(seconds * S)
        while self.clock.now_ns() < end:
            t = self.clock.now_ns()
            for name, cycle in self._cycles.items():
                if t % cycle or name in self.mute or t < self.send_from_s.get(name, 0.0) * S:
                    continue
                if name in self.frozen and name in self._last_payload:
                    data = self._last_payload[name]  # the same frame again, counter and all
                else:
                    data = bytes(self._encoders[name].encode(self.values[name]))
                    self._last_payload[name] = data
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
                for frame in self.core.tick(t):
                    self._ecu.send(frame)
                if self.persist is not None:
                    self.persist.after_tick(t)
                self._consume(t)
            self.clock.advance(BASE_NS)
        return self.published[start:]

    def _consume(self, t_ns: int) -> None:
        while (msg := self._consumer.recv(timeout=0)) is not None:
            name = self._ids.get(msg.arbitration_id)
            if name is not None:
                self._pending[name] = self.db.decode_message(
                    msg.arbitration_id, msg.data, decode_choices=False
                )
        if len(self._pending) == 2:
            temps, status = self._pending["VirtualTemps"], self._pending["VirtualTempStatus"]
            self.published.append(
                Published(
                    t_ns / S,
                    ServiceMode(int(status["ServiceMode"])),
                    FaultFlag(int(status["FaultFlags"])),
                    (
                        Qualifier(int(status["StagnantCoolantTempQual"])),
                        Qualifier(int(status["ValveBridgeTempQual"])),
                        Qualifier(int(status["CoolantTempEngineOutModelQual"])),
                    ),
                    {k: float(v) for k, v in temps.items() if not k.startswith("VirtualTemps_")},
                )
            )
            self._pending = {}


def first(published: list[Published], condition) -> float | None:
    """The time of the first published status that meets ``condition`` (None: never)."""
    return next((p.t_s for p in published if condition(p)), None)


def mode_seconds(published: list[Published]) -> dict[str, float]:
    """Seconds in each mode as published (each status holds until the next one)."""
    out: dict[str, float] = {}
    for a, b in itertools.pairwise(published):
        key = a.mode.name.lower()
        out[key] = out.get(key, 0.0) + (b.t_s - a.t_s)
    return out
