"""A vehicle on the bus: the input frames of a car driving a cycle, with E2E protection.

:class:`VehicleSim` follows a speed trace (a legal cycle, constant speed or a CSV) with the
driver/vehicle model (:func:`vtms_ecu.model.driver.drive`) and sends what the vehicle's ECUs
would send: ``EngineData`` (engine speed, BMEP, running), ``VehicleData`` (speed, ambient) and
``CoolantData`` (the measured coolant temperature, pump and fan duty) at their DBC cycle
times. The "measured" coolant temperature comes from a plant: a second instance of the thermal
model driven with the true operating point. Like the core it never reads a clock: the shell
asks for :meth:`VehicleSim.next_ns` and calls :meth:`VehicleSim.frames_due` at that time.

``speed`` accelerates the drive: the cycle (and the plant) runs ``speed`` times faster than
the frame times, which stay at their cycle times; the inputs then change ``speed`` times
faster too, and a large factor trips the daemon's rate supervision (vehicle speed, say).
With ``loop`` the cycle starts again at its end (the plant keeps its warm state); without
it, :attr:`finished` tells when it is over.
"""

from __future__ import annotations

import math
import threading
from bisect import bisect_right

import can
from cantools.database import Database

from vtms_ecu.canio.codec import FrameEncoder, make_encoder
from vtms_ecu.canio.dbc import COOLANT_PUMP_MECHANICAL, INPUT_MESSAGES, cycle_time_ns
from vtms_ecu.canio.units import K_to_degc
from vtms_ecu.cycles import load_cycle
from vtms_ecu.model.driver import drive
from vtms_ecu.model.network import Inputs, Model, State
from vtms_ecu.model.params import ENGINE_OUTLET
from vtms_ecu.vehicle import Vehicle

from .clock import Clock
from .daemon import BusLink

__all__ = ["VehicleSim", "run_live"]

_NS = 1_000_000_000
_RAD_S_TO_RPM = 60.0 / (2.0 * math.pi)
#: Run-up and spin-down rate of the crankshaft, 12000 rpm/s: from idle to rest in 70 ms.
#: Brisk (a real engine takes a few tenths of a second) but within the supervision's rate
#: limit, and below its 700 rpm "stopped" limit within one EngineData frame of a stop.
ENGINE_SLEW_RAD_S2 = 12000.0 / _RAD_S_TO_RPM
#: Above this the engine ECU reports combustion (EngineRunning = 1) at a start.
CRANKING_SPEED_RAD_S = 400.0 / _RAD_S_TO_RPM


def _clip(value: float, lo: float, hi: float) -> float:
    return min(max(value, lo), hi)


class VehicleSim:
    """Input frames of one vehicle on one cycle, at absolute times from ``t = 0``."""

    def __init__(
        self,
        db: Database,
        vehicle: Vehicle,
        cycle: str = "nedc",
        ambient_K: float = 293.15,
        *,
        initial_K: float | None = None,
        speed: float = 1.0,
        loop: bool = False,
    ) -> None:
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"speed must be a positive factor, got {speed!r}")
        time_s, speed_m_s = load_cycle(cycle)
        trace = drive(time_s, speed_m_s, vehicle.driveline)
        self.cycle = cycle
        self.speed = float(speed)
        self.loop = loop
        self.ambient_K = float(ambient_K)
        self._t0_s = float(trace.time_s[0])
        self.duration_s = float(trace.time_s[-1] - trace.time_s[0])
        self._time_s = trace.time_s.tolist()
        self._lists = (
            trace.engine_speed_rad_s.tolist(),
            trace.bmep_Pa.tolist(),
            trace.vehicle_speed_m_s.tolist(),
        )
        self._running = trace.engine_running.tolist()
        self._encoders: dict[str, FrameEncoder] = {n: make_encoder(db, n) for n in INPUT_MESSAGES}
        self._cycle_ns = {n: cycle_time_ns(db, n) for n in INPUT_MESSAGES}
        self._next_ns = dict.fromkeys(INPUT_MESSAGES, 0)
        self._electric_pump = vehicle.thermal.pump.kind == "electric"
        self._plant = Model(vehicle.thermal)
        self.plant_state = State.uniform(ambient_K if initial_K is None else initial_K)
        self._plant_t_s = 0.0
        self._fan_duty = 0.0
        self.frames_sent = 0
        self._crank_t_ns: int | None = None
        self._crank_speed = 0.0
        #: The operating point last sent (SI), for views and summaries.
        self.point: dict[str, float | bool | int] = {}

    # ------------------------------------------------------------------ timing
    def cycle_time_s(self, t_ns: int) -> float:
        """Time into the cycle at frame time ``t_ns`` (wrapped when looping)."""
        t = t_ns / _NS * self.speed
        if self.loop and self.duration_s > 0:
            t = math.fmod(t, self.duration_s)
        return min(t, self.duration_s)

    def finished(self, t_ns: int) -> bool:
        return not self.loop and t_ns / _NS * self.speed >= self.duration_s

    def next_ns(self) -> int:
        """Frame time of the next frame due."""
        return min(self._next_ns.values())

    @property
    def temp_coolant_K(self) -> float:
        """The plant's engine-out coolant temperature: what the sensor measures."""
        return float(self.plant_state.temps_K[ENGINE_OUTLET])

    # ------------------------------------------------------------------ frames
    def frames_due(self, t_ns: int) -> list[can.Message]:
        """Every frame due at or before ``t_ns``, in the DBC's message order, stamped."""
        frames: list[can.Message] = []
        for name in INPUT_MESSAGES:
            due = self._next_ns[name]
            if due > t_ns:
                continue
            frames.append(self._frame(name, due))
            self._next_ns[name] = due + self._cycle_ns[name]
        self.frames_sent += len(frames)
        return frames

    def _frame(self, name: str, t_ns: int) -> can.Message:
        point = self._point(t_ns)
        if name == "EngineData":
            speed_rad_s, running = self._crankshaft(t_ns, point)
            bmep_bar = point["bmep_Pa"] / 1e5 if running else min(point["bmep_Pa"] / 1e5, 0.0)
            values = {
                "EngineSpeed": _clip(speed_rad_s * _RAD_S_TO_RPM, 0.0, 16000.0),
                "BMEP": _clip(bmep_bar, -10.0, 40.0),
                "EngineRunning": 1 if running else 0,
            }
        elif name == "VehicleData":
            values = {
                "VehicleSpeed": _clip(point["vehicle_speed_m_s"] * 3.6, 0.0, 400.0),
                "AmbientTemp": _clip(K_to_degc(self.ambient_K), -50.0, 100.0),
            }
        else:
            self._advance_plant(t_ns, point)
            if self._electric_pump:
                pump = 100.0 if point["engine_running"] else 0.0
            else:
                pump = COOLANT_PUMP_MECHANICAL
            values = {
                "CoolantTempEngineOut": _clip(K_to_degc(self.temp_coolant_K), -50.0, 200.0),
                "CoolantPumpDuty": pump,
                "FanDuty": _clip(self._fan_duty * 100.0, 0.0, 100.0),
            }
        encoder = self._encoders[name]
        return can.Message(
            timestamp=t_ns / _NS,
            arbitration_id=encoder.frame_id,
            is_extended_id=False,
            data=encoder.encode(values),
        )

    def _crankshaft(self, t_ns: int, point: dict[str, float | bool | int]) -> tuple[float, bool]:
        """Engine speed as the engine ECU measures it: the crankshaft has inertia (it runs up
        and spins down at ENGINE_SLEW_RAD_S2, in frame time) and combustion is reported only
        above the cranking speed; the driver model's trace jumps at start and stop."""
        target = float(point["engine_speed_rad_s"])
        last_t = self._crank_t_ns
        if last_t is None:
            speed = target
        else:
            step = ENGINE_SLEW_RAD_S2 * (t_ns - last_t) / _NS
            speed = self._crank_speed + _clip(target - self._crank_speed, -step, step)
        self._crank_t_ns, self._crank_speed = t_ns, speed
        return speed, bool(point["engine_running"]) and speed >= CRANKING_SPEED_RAD_S

    def _point(self, t_ns: int) -> dict[str, float | bool]:
        if self.point.get("t_ns") == t_ns:  # VehicleData and CoolantData share their times
            return self.point
        t = self._t0_s + self.cycle_time_s(t_ns)
        times = self._time_s
        # Linear interpolation on plain lists: numpy's per-call cost dominates for scalars.
        k = max(0, min(bisect_right(times, t) - 1, len(times) - 2))
        w = min(max((t - times[k]) / (times[k + 1] - times[k]), 0.0), 1.0)
        if self._running[k] != self._running[k + 1]:
            w = 0.0 if w < 1.0 else 1.0  # engine start or stop: hold, an ECU sends no ramp
        speed, bmep, vspeed = (a[k] + w * (a[k + 1] - a[k]) for a in self._lists)
        self.point = {
            "t_ns": t_ns,
            "cycle_time_s": t - self._t0_s,
            "engine_speed_rad_s": speed,
            "bmep_Pa": bmep,
            "vehicle_speed_m_s": vspeed,
            "engine_running": self._running[k + 1 if w >= 1.0 else k],
        }
        return self.point

    def _advance_plant(self, t_ns: int, point: dict[str, float | bool]) -> None:
        t_s = t_ns / _NS * self.speed  # plant time runs with the cycle, unwrapped
        dt_s = t_s - self._plant_t_s
        if dt_s <= 0:
            return
        inputs = Inputs(
            float(point["engine_speed_rad_s"]),
            float(point["bmep_Pa"]),
            float(point["vehicle_speed_m_s"]),
            self.ambient_K,
            bool(point["engine_running"]),
            (1.0 if point["engine_running"] else 0.0) if self._electric_pump else None,
            None,  # the thermostatic fan switch decides; its duty goes out in CoolantData
        )
        self.plant_state, info = self._plant.step(self.plant_state, inputs, dt_s)
        self._fan_duty = info.fan_duty
        self._plant_t_s = t_s


def run_live(
    sim: VehicleSim,
    link: BusLink,
    clock: Clock,
    stop: threading.Event,
    until_ns: int | None = None,
) -> None:
    """Send the simulator's frames on ``link`` at their absolute times until ``stop``.

    Frame times count from the clock's time at the call. While the bus is down the frames
    due are dropped (the cycle goes on); send errors are the link's business.
    """
    t0_ns = clock.now_ns()
    while not stop.is_set():
        due_ns = t0_ns + sim.next_ns()
        if sim.finished(due_ns - t0_ns) or (until_ns is not None and due_ns >= until_ns):
            break
        clock.idle_until(due_ns, stop)
        now = clock.now_ns()
        if stop.is_set() or now < due_ns:
            continue
        frames = sim.frames_due(due_ns - t0_ns)
        if link.ensure(now):
            for frame in frames:
                frame.timestamp = now / _NS
                link.send(frame)
