"""The frames of the test car of ``user_car.dbc``: its engine, body and secured coolant ECUs.

Time is data: :meth:`UserCar.frames` gives the frames due at ``t_ns`` (ENG_STATUS every 10 ms,
alternating its two multiplexed pages; BODY_STATUS with counter and checksum and the
authenticated SECURE_COOLANT every 100 ms).
"""

from __future__ import annotations

import os
from pathlib import Path

import can
import cantools

from vtms_ecu.canio.protection import SecOcSpec, checksum_value
from vtms_ecu.canio.secoc import SecOcProtector

HERE = Path(__file__).parent
DBC = HERE / "user_car.dbc"
MAP = HERE / "user_car.toml"
KEY = bytes(range(16))
MS = 1_000_000
SECOC_DATA_ID = 0x2A


def secoc_map(folder: Path) -> Path:
    """The user car's map with the coolant and fan from the authenticated message."""
    key = folder / "secoc.key"
    key.write_bytes(KEY)
    os.chmod(key, 0o600)
    (folder / "user_car.dbc").write_bytes(DBC.read_bytes())
    text = MAP.read_text()
    text = text.replace(
        '[inputs.coolant_temp]\nmessage = "ENG_STATUS"\nsignal = "CoolantF"',
        '[inputs.coolant_temp]\nmessage = "SECURE_COOLANT"\nsignal = "CoolantC"',
    ).replace(
        "[inputs.fan]\nconstant_pct = 0",
        '[inputs.fan]\nmessage = "SECURE_COOLANT"\nsignal = "FanPct"',
    )
    text += (
        f'\n[messages.SECURE_COOLANT]\nprotection = "secoc"\ndata_id = {SECOC_DATA_ID}\n'
        f'key_file = "{key}"\nfreshness_bits = 8\nmac_bits = 24\n'
    )
    path = folder / "secoc_car.toml"
    path.write_text(text)
    return path


class UserCar:
    def __init__(self, rpm: float = 1500.0, torque_Nm: float = 80.0, coolant_degC: float = 60.0):
        self.db = cantools.database.load_file(DBC)
        self.rpm, self.torque_Nm, self.coolant_degC = rpm, torque_Nm, coolant_degC
        self.mph, self.ambient_F, self.fan_pct = 30.0, 68.0, 10.0
        self._k = 0
        self._counter = 0
        spec = SecOcSpec(data_id=SECOC_DATA_ID, key=KEY)
        self.secoc = SecOcProtector(spec, 8)
        self._eng = self.db.get_message_by_name("ENG_STATUS")
        self._body = self.db.get_message_by_name("BODY_STATUS")
        self._cool = self.db.get_message_by_name("SECURE_COOLANT")

    def body(self) -> bytes:
        data = bytearray(
            self._body.encode(
                {
                    "VehSpeedMph": self.mph,
                    "AmbientF": self.ambient_F,
                    "Counter": self._counter % 16,
                    "Checksum": 0,
                }
            )
        )
        data[7] = checksum_value("toyota", bytes(data), 7, self._body.frame_id)
        self._counter += 1
        return bytes(data)

    def secure_coolant(self) -> bytes:
        payload = self._cool.encode(
            {"CoolantC": self.coolant_degC, "FanPct": self.fan_pct, "FreshnessValue": 0, "Mac": 0}
        )
        return self.secoc.secure(payload[: self.secoc.authentic_length])

    def frames(self, t_ns: int) -> list[can.Message]:
        """The frames due at ``t_ns`` (call every 10 ms)."""
        k, self._k = self._k, self._k + 1
        if k % 2 == 0:
            values = {"Page": 0, "EngRPM": self.rpm, "CoolantF": 150.0}
        else:
            values = {"Page": 1, "TorqueNm": self.torque_Nm, "OilPressure": 300.0}
        out = [can.Message(arbitration_id=self._eng.frame_id, is_extended_id=False,
                           data=self._eng.encode(values), timestamp=t_ns / 1e9)]  # fmt: skip
        if k % 10 == 0:
            out.append(can.Message(arbitration_id=self._body.frame_id, is_extended_id=True,
                                   data=self.body(), timestamp=t_ns / 1e9))  # fmt: skip
            out.append(can.Message(arbitration_id=self._cool.frame_id, is_extended_id=False,
                                   data=self.secure_coolant(), timestamp=t_ns / 1e9))  # fmt: skip
        return out
