"""Input frames for the service tests (a module of its own, not conftest: several test
folders have a conftest.py, and only one of them can be imported as ``conftest``)."""

from __future__ import annotations

import can
from cantools.database import Database

from vtms_ecu.canio.codec import make_encoder
from vtms_ecu.canio.dbc import INPUT_MESSAGES

MS = 1_000_000

#: Nominal values of each input message in DBC units: a warm engine at part load.
NOMINAL: dict[str, dict[str, float]] = {
    "EngineData": {"EngineSpeed": 2000.0, "BMEP": 8.0, "EngineRunning": 1},
    "VehicleData": {"VehicleSpeed": 50.0, "AmbientTemp": 20.0},
    "CoolantData": {"CoolantTempEngineOut": 20.0, "CoolantPumpDuty": 127.5, "FanDuty": 0.0},
}
#: The same point with the engine warm: what a sensor reads after a minute or more at 8 bar
#: (a coolant that stays at 20 degC that long is a stuck sensor: the fuel's heat warms it).
WARM = {"CoolantData": {"CoolantTempEngineOut": 88.0}}


class InputFrames:
    """Protected input frames as the vehicle sends them (one E2E counter per message)."""

    def __init__(self, db: Database) -> None:
        self.db = db
        self.encoders = {name: make_encoder(db, name) for name in INPUT_MESSAGES}
        self.cycle_ns = {
            name: int(db.get_message_by_name(name).cycle_time) * MS for name in INPUT_MESSAGES
        }

    def frame(self, name: str, **values: float) -> can.Message:
        encoder = self.encoders[name]
        data = encoder.encode({**NOMINAL[name], **values})
        return can.Message(arbitration_id=encoder.frame_id, is_extended_id=False, data=data)

    def nominal(
        self,
        t0_ns: int,
        t1_ns: int,
        skip: tuple[str, ...] = (),
        values: dict[str, dict[str, float]] | None = None,
    ):
        """Every input frame at its cycle in [t0, t1): (frame, t_ns), time-ordered;
        ``values`` overrides nominal values per message."""
        values = values or {}
        out = []
        for name, cycle in self.cycle_ns.items():
            if name in skip:
                continue
            t = t0_ns
            while t < t1_ns:
                out.append((t, list(self.cycle_ns).index(name), name))
                t += cycle
        out.sort()
        return [(self.frame(name, **values.get(name, {})), t) for t, _, name in out]
