"""The plant's records: its inputs on a time grid, its state, and the trace of a run."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vtms_ecu.model.driver import DriveTrace

from .engine import OperatingPoints
from .layout import IDX, N
from .properties import FloatArray


@dataclass(frozen=True)
class PlantInputs:
    """Operating point on a uniform time grid (SI); the grid's step is the integration step."""

    time_s: FloatArray
    engine_speed_rad_s: FloatArray
    bmep_Pa: FloatArray
    engine_running: FloatArray
    fuel_cut_off: FloatArray
    vehicle_speed_m_s: FloatArray
    ambient_K: FloatArray
    wheel_power_W: FloatArray

    @classmethod
    def from_drive(cls, drive: DriveTrace, ambient_K: float, dt_s: float) -> PlantInputs:
        """The driver model's trace resampled on a dt grid (speeds interpolated, flags held)."""
        t = np.arange(drive.time_s[0], drive.time_s[-1] + 1e-9, dt_s)
        held = np.clip(np.searchsorted(drive.time_s, t, side="right") - 1, 0, len(drive.time_s) - 1)

        def lin(x: FloatArray) -> FloatArray:
            return np.interp(t, drive.time_s, x)

        running = drive.engine_running[held].astype(np.float64)
        return cls(
            time_s=t,
            engine_speed_rad_s=lin(drive.engine_speed_rad_s) * running,
            bmep_Pa=lin(drive.bmep_Pa) * running,
            engine_running=running,
            fuel_cut_off=drive.fuel_cut_off[held].astype(np.float64),
            vehicle_speed_m_s=lin(drive.vehicle_speed_m_s),
            ambient_K=np.full(len(t), float(ambient_K)),
            wheel_power_W=lin(drive.wheel_power_W),
        )


@dataclass(frozen=True)
class PlantState:
    temps_K: FloatArray
    pellet_K: float
    lift: float
    fan_on: bool = False

    @classmethod
    def soaked(cls, temp_K: float) -> PlantState:
        """Every cell at one temperature (a soaked engine), thermostat closed."""
        return cls(np.full(N, float(temp_K)), float(temp_K), 0.0, False)


@dataclass(frozen=True)
class PlantTrace:
    """A run: cell temperatures at every grid time, circuit states, and the energy ledger."""

    time_s: FloatArray
    temps_K: FloatArray  # (steps + 1, cells)
    lift: FloatArray
    fan_on: FloatArray
    mdot_coolant_kg_s: FloatArray
    saturation_K: FloatArray
    inputs: PlantInputs
    op: OperatingPoints
    energy_J: dict[str, float]  # heat in (> 0) or out (< 0) through each boundary, summed
    stored_J: float  # sum C (T_end - T_start)
    final: PlantState
    capacity_J_per_K: FloatArray = field(repr=False)

    def node(self, name: str) -> FloatArray:
        return self.temps_K[:, IDX[name]]

    @property
    def energy_residual_J(self) -> float:
        return self.stored_J - sum(self.energy_J.values())
