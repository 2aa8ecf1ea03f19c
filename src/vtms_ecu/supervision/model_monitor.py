"""Model supervision: a valid state, a closed energy balance and rationality against the sensor.

The service reports each model step as a :class:`ModelCheck` (plain numbers: this module does
not import the model). :class:`ModelMonitor` answers whether the state must be re-initialised
and which model faults are active:

* **state invalid**: a temperature not finite or outside ``state_bounds_K``, or an energy
  balance of the step (heat in - heat rejected - heat stored) that does not close within
  ``energy_rel_tol`` of the energies involved (plus ``energy_abs_tol_J``). Re-initialise at once.
* **divergence** (an OBD-II rationality monitor): while coolant flows past the sensor, the
  sensor is plausible and the model's engine-out coolant is above ``divergence_enable_K``, the
  two more than ``divergence_threshold_K`` apart for ``divergence_debounce_s``. Re-initialise from
  the sensor; the fault then holds for ``divergence_hold_s`` (the re-initialised state has to
  settle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from vtms_ecu.supervision.checks import Debounce, Hold

if TYPE_CHECKING:  # supervision.sigma imports the verdicts, which import this module's users
    from vtms_ecu.supervision.arbitration import StateFacts
    from vtms_ecu.supervision.sigma import OutputSigmas

__all__ = ["ModelCheck", "ModelMonitor", "ModelMonitorParams", "ModelStatus"]

_NS = 1_000_000_000


@dataclass(frozen=True, slots=True)
class ModelCheck:
    """One model step as the supervision sees it.

    ``temp_engine_out_model_K`` is the model's engine-out coolant *before* any correction by the
    sensor (the prediction the rationality monitor compares with the measurement);
    ``temp_engine_out_corrected_K`` the value after it (None: not corrected). Their
    difference step by step is how far the model *wanted* to move, which the frozen-sensor check
    needs even while the observer holds the model on a stuck sensor. ``sigma_K`` is the
    1-sigma of each published output after the step (:mod:`~vtms_ecu.supervision.sigma`).
    ``temp_engine_out_reference_K`` is the open-loop reference's engine-out (the energy
    balance without the sensor), ``facts`` what the state checks need and ``outputs_K`` the
    published outputs (:mod:`~vtms_ecu.supervision.arbitration`); None: not checked.
    """

    temp_engine_out_model_K: float
    coolant_flowing: bool
    temps_finite: bool
    temp_min_K: float
    temp_max_K: float
    energy_residual_J: float = 0.0
    energy_scale_J: float = 0.0
    temp_engine_out_corrected_K: float | None = None
    sigma_K: OutputSigmas | None = None
    temp_engine_out_reference_K: float | None = None
    facts: StateFacts | None = None
    outputs_K: tuple[float, float, float, float] | None = None

    @classmethod
    def from_step(
        cls,
        temps_K: Any,
        temp_engine_out_model_K: float,
        mdot_coolant_kg_s: float,
        heat_in_J: float = 0.0,
        rejected_J: float = 0.0,
        stored_J: float = 0.0,
        temp_engine_out_corrected_K: float | None = None,
        sigma_K: OutputSigmas | None = None,
        temp_engine_out_reference_K: float | None = None,
        facts: StateFacts | None = None,
        outputs_K: tuple[float, float, float, float] | None = None,
    ) -> ModelCheck:
        """Build from the state's node temperatures and the step's energy figures."""
        temps = np.asarray(temps_K, dtype=np.float64)
        finite = bool(np.all(np.isfinite(temps))) and math.isfinite(temp_engine_out_model_K)
        residual = heat_in_J - rejected_J - stored_J
        scale = abs(heat_in_J) + abs(rejected_J) + abs(stored_J)
        return cls(
            temp_engine_out_model_K=float(temp_engine_out_model_K),
            coolant_flowing=mdot_coolant_kg_s > 1e-4,
            temps_finite=finite,
            temp_min_K=float(np.min(temps)) if finite else math.nan,
            temp_max_K=float(np.max(temps)) if finite else math.nan,
            energy_residual_J=residual if math.isfinite(residual) else math.inf,
            energy_scale_J=scale if math.isfinite(scale) else 0.0,
            temp_engine_out_corrected_K=temp_engine_out_corrected_K,
            sigma_K=sigma_K,
            temp_engine_out_reference_K=temp_engine_out_reference_K,
            facts=facts,
            outputs_K=outputs_K,
        )


@dataclass(frozen=True)
class ModelMonitorParams:
    state_bounds_K: tuple[float, float] = (200.0, 1200.0)
    energy_rel_tol: float = 1e-6  # the model closes to round-off (1e-12 relative)
    energy_abs_tol_J: float = 1.0
    divergence_threshold_K: float = 10.0
    divergence_enable_K: float = 318.15  # 45 degC: below it warm-up transients dominate
    divergence_debounce_s: float = 5.0
    divergence_hold_s: float = 30.0


@dataclass(frozen=True, slots=True)
class ModelStatus:
    invalid: bool  # the state is not usable: re-initialise now
    diverged: bool  # the rationality monitor fired at this step: re-initialise from the sensor
    divergence_active: bool  # the divergence fault (held after the re-initialisation)
    reason: str = ""


class ModelMonitor:
    """Per-step model checks; see the module docstring for the rules."""

    def __init__(self, params: ModelMonitorParams) -> None:
        self.params = params
        self._debounce = Debounce(round(params.divergence_debounce_s * _NS), 0)
        self._hold = Hold(round(params.divergence_hold_s * _NS))

    def update(self, t_ns: int, check: ModelCheck, measured_K: float | None) -> ModelStatus:
        """``measured_K``: the plausible sensor value, None while the sensor is not usable."""
        p = self.params
        lo, hi = p.state_bounds_K
        reason = ""
        if not check.temps_finite:
            reason = "state not finite"
        elif check.temp_min_K < lo or check.temp_max_K > hi:
            reason = f"state outside {lo:g}..{hi:g} K"
        elif not abs(check.energy_residual_J) <= (
            p.energy_rel_tol * check.energy_scale_J + p.energy_abs_tol_J
        ):
            reason = f"energy balance off by {check.energy_residual_J:.3g} J"
        if reason:
            self._debounce.reset()
            return ModelStatus(True, False, self._hold.active(t_ns), reason)
        apart = (
            measured_K is not None
            and check.coolant_flowing
            and check.temp_engine_out_model_K > p.divergence_enable_K
            and abs(check.temp_engine_out_model_K - measured_K) > p.divergence_threshold_K
        )
        diverged = self._debounce.update(t_ns, apart)
        if diverged:
            self._debounce.reset()  # re-initialised now; a new divergence has to build up again
            self._hold.trigger(t_ns)
            reason = (
                f"model engine-out {check.temp_engine_out_model_K:.1f} K vs sensor "
                f"{measured_K:.1f} K"
            )
        return ModelStatus(False, diverged, self._hold.active(t_ns), reason)
