"""A J1939 engine on the bus (tests, benchmarks, HIL): EEC1, ET1, CCVS1, AMB, FD1 at their
cycle times (the packaged DBC).

Fields are encoded by cantools from physical values; ``speed_raw``/``coolant_raw`` put a raw
value of the "error" or "not available" range on the wire instead, as a real engine does when
a sensor fails. Time is data: :meth:`J1939Engine.step` advances it and returns the frames due.
"""

from __future__ import annotations

from pathlib import Path

import can
import cantools

DBC = Path(__file__).resolve().parents[1] / "dbc" / "j1939_engine.dbc"
MS = 1_000_000


class J1939Engine:
    def __init__(
        self,
        rpm: float,
        torque_pct: float,
        coolant_degC: float,
        *,
        ambient_degC: float = 21.0,
        speed_kmh: float = 50.0,
        fan_pct: float = 20.0,
        source_address: int = 0x00,
    ) -> None:
        self.db = cantools.database.load_file(DBC)
        self.rpm, self.torque_pct, self.coolant_degC = rpm, torque_pct, coolant_degC
        self.ambient_degC, self.speed_kmh, self.fan_pct = ambient_degC, speed_kmh, fan_pct
        self.source_address = source_address
        self.speed_raw: int | None = None
        self.coolant_raw: int | None = None
        self.t_ns = 0
        self._next = {m.name: 0 for m in self.db.messages}

    def _raw(self, name: str, physical: dict[str, float]) -> dict[str, int]:
        message = self.db.get_message_by_name(name)
        raw = {}
        for s in message.signals:
            value = physical.get(s.name)
            if value is None:
                raw[s.name] = (1 << s.length) - 1  # not available
            else:
                raw[s.name] = round((value - s.offset) / s.scale)
        return raw

    def frame(self, name: str) -> can.Message:
        values = {
            "EEC1": {
                "EngSpeed": self.rpm,
                "ActualEngPercentTorque": self.torque_pct,
                "DriversDemandEngPercentTorque": self.torque_pct,
                "EngTorqueMode": 0,
            },
            "ET1": {"EngCoolantTemp": self.coolant_degC},
            "CCVS1": {"WheelBasedVehicleSpeed": self.speed_kmh, "ParkingBrakeSwitch": 0},
            "AMB": {"AmbientAirTemp": self.ambient_degC, "BarometricPress": 100.0},
            "FD1": {"EstimatedPercentFanSpeed": self.fan_pct},
        }[name]
        raw = self._raw(name, values)
        if name == "EEC1" and self.speed_raw is not None:
            raw["EngSpeed"] = self.speed_raw
        if name == "ET1" and self.coolant_raw is not None:
            raw["EngCoolantTemp"] = self.coolant_raw
        message = self.db.get_message_by_name(name)
        data = message.encode(raw, scaling=False, strict=False)
        can_id = (message.frame_id & ~0xFF) | self.source_address
        return can.Message(arbitration_id=can_id, is_extended_id=True, data=data)

    def step(self, dt_ns: int) -> list[can.Message]:
        """Advance by ``dt_ns``; the frames due in that time (in time order per message)."""
        self.t_ns += dt_ns
        out = []
        for message in self.db.messages:
            while self._next[message.name] <= self.t_ns:
                out.append(self.frame(message.name))
                self._next[message.name] += int(message.cycle_time) * MS
        return out
