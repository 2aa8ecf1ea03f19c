"""From what a frame carries to the model's inputs: the input map's small expressions.

A mapped frame yields SI quantities (:class:`~vtms_ecu.canio.mapped.MappedFrame`); most are
model inputs already. The others become one here, with the vehicle file:

* ``torque_Nm`` -> ``bmep_Pa = 4 pi T / V_d`` (four-stroke; ``V_d`` the displacement);
* ``torque_fraction`` (J1939 actual percent torque) x the reference torque (the latest received
  from its message, else the map's or the vehicle's fixed value) -> torque -> BMEP;
* ``load_fraction`` (OBD-II calculated load) or ``mdot_air_kg_s`` (mass air flow) -> BMEP
  through :mod:`vtms_ecu.airflow`, the same code ``vtms-ecu import`` runs, at the latest engine
  speed; below :data:`RUNNING_MIN_RPM` the engine is stopped and BMEP is 0, as on import;
* ``engine_running`` from the engine speed when the map says so.

NaN (a J1939 "not available") stays NaN: it reaches the supervision as a missing value.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from vtms_ecu.airflow import air_flow_from_load, bmep_from_air_flow
from vtms_ecu.canio.units import RPM_TO_RAD_S
from vtms_ecu.inputmap import InputMap
from vtms_ecu.vehicle import Vehicle

__all__ = ["RUNNING_MIN_RPM", "Derivation"]

#: Below this engine speed an air-flow BMEP is 0 (the import presets' rule).
RUNNING_MIN_RPM = 400.0
_FOUR_PI = 4.0 * math.pi


class Derivation:
    """Turns the quantities of one source's frame into model inputs (state: the latest engine
    speed and reference torque)."""

    def __init__(self, input_map: InputMap, vehicle: Vehicle) -> None:
        self._vehicle = vehicle
        self._displacement_m3 = vehicle.engine.displacement_m3
        bmep = input_map.input("bmep")
        running = input_map.input("engine_running")
        self._reference_Nm = bmep.reference_torque_Nm
        if bmep.via == "percent_torque" and self._reference_Nm is None:
            self._reference_Nm = vehicle.engine.max_torque_Nm
        self._running_from_speed = running.via == "engine_speed"
        self._running_min = running.running_min_speed_rad_s
        self._speed_rad_s = math.nan
        #: Whether a frame of some source needs this step at all (the contract's never do).
        self.needed = bmep.via != "signal" or self._running_from_speed
        self._torque_percent_ref_from_bus = bmep.reference_source is not None

    @property
    def reference_torque_Nm(self) -> float | None:
        return self._reference_Nm

    def __call__(self, values: Mapping[str, object]) -> dict[str, object]:
        """The model inputs in ``values`` (a copy; the expressions evaluated)."""
        out = dict(values)
        speed = out.get("engine_speed_rad_s")
        if isinstance(speed, float):
            self._speed_rad_s = speed
            if self._running_from_speed:
                out["engine_running"] = (
                    math.nan if math.isnan(speed) else speed >= self._running_min
                )
        ref = out.pop("reference_torque_Nm", None)
        if isinstance(ref, float) and math.isfinite(ref) and ref > 0:
            self._reference_Nm = ref
        if "torque_Nm" in out:
            out["bmep_Pa"] = _FOUR_PI * float(out.pop("torque_Nm")) / self._displacement_m3  # type: ignore[arg-type]
        if "torque_fraction" in out:
            fraction = float(out.pop("torque_fraction"))  # type: ignore[arg-type]
            ref_Nm = self._reference_Nm if self._reference_Nm is not None else math.nan
            out["bmep_Pa"] = _FOUR_PI * fraction * ref_Nm / self._displacement_m3
        if "load_fraction" in out:
            load = float(out.pop("load_fraction"))  # type: ignore[arg-type]
            mdot = air_flow_from_load(
                np.array([load]), np.array([self._speed_rad_s]), self._vehicle
            )
            out["bmep_Pa"] = self._airflow_bmep(mdot)
        if "mdot_air_kg_s" in out:
            mdot = np.array([float(out.pop("mdot_air_kg_s"))])  # type: ignore[arg-type]
            out["bmep_Pa"] = self._airflow_bmep(mdot)
        return out

    def _airflow_bmep(self, mdot_air_kg_s: np.ndarray) -> float:
        speed = self._speed_rad_s
        if not (math.isfinite(speed) and math.isfinite(float(mdot_air_kg_s[0]))):
            return math.nan
        if speed < RUNNING_MIN_RPM * RPM_TO_RAD_S:
            return 0.0
        bmep = bmep_from_air_flow(mdot_air_kg_s, np.array([speed]), self._vehicle)
        return float(bmep[0])
