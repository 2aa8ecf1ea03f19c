"""A supervisor built from the project's DBC and a harness that feeds it frames and ticks."""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.canio.si import si_inputs
from vtms_ecu.supervision.inputs import INPUT_SIGNALS, SupervisionParams
from vtms_ecu.supervision.model_monitor import ModelCheck
from vtms_ecu.supervision.sigma import OutputSigmas, SigmaRule
from vtms_ecu.supervision.supervisor import Supervisor, TickVerdict

REPO = Path(__file__).resolve().parents[2]
MS = 1_000_000
S = 1_000_000_000
TICK_NS = 100 * MS
BASE_NS = 10 * MS

FALLBACK_SPEED = 400.0
FALLBACK_BMEP = 18.0e5

#: A warm engine at part load: every value well inside its limits.
NOMINAL: dict[str, dict[str, float | bool | None]] = {
    "EngineData": {"engine_speed_rad_s": 200.0, "bmep_Pa": 6.0e5, "engine_running": True},
    "VehicleData": {"vehicle_speed_m_s": 20.0, "temp_ambient_K": 293.15},
    "CoolantData": {
        "temp_coolant_engine_out_K": 358.15,
        "coolant_pump_duty": None,
        "fan_duty": 0.0,
    },
}


def dbc_setup() -> tuple[dict[str, int], dict[str, tuple[float, float]]]:
    """Cycle times [ns] and SI limits of the input signals, read from the DBC."""
    db = load_database(REPO / "dbc" / "vtms_ecu.dbc")
    cycles: dict[str, int] = {}
    limits: dict[str, tuple[float, float]] = {}
    for name in INPUT_SIGNALS:
        msg = db.get_message_by_name(name)
        cycles[name] = int(msg.cycle_time) * MS
        for sig in msg.signals:
            if sig.minimum is None or sig.maximum is None:
                continue
            lo, hi = si_inputs({sig.name: sig.minimum}), si_inputs({sig.name: sig.maximum})
            for si_name in lo:
                if isinstance(lo[si_name], float) and isinstance(hi[si_name], float):
                    limits[si_name] = (lo[si_name], hi[si_name])
    return cycles, limits


def make_supervisor(sigma_rule: SigmaRule | None = None, **overrides: object) -> Supervisor:
    cycles, limits = dbc_setup()
    params = SupervisionParams(FALLBACK_SPEED, FALLBACK_BMEP, **overrides)  # type: ignore[arg-type]
    return Supervisor(cycles, limits, params, sigma_rule=sigma_rule)


@dataclass
class Harness:
    """Sends every input message at its DBC cycle and ticks every 100 ms, on a fake time line.

    ``values`` can be changed between runs; messages in ``mute`` are not sent, those in
    ``corrupt`` are sent as E2E-rejected frames. ``model_K`` (a number or a function of the
    verdict) is reported as the model's engine-out coolant after each tick, with ``sigma_K``.
    """

    sup: Supervisor
    t_ns: int = 0
    values: dict[str, dict[str, float | bool | None]] = field(
        default_factory=lambda: copy.deepcopy(NOMINAL)
    )
    mute: set[str] = field(default_factory=set)
    corrupt: set[str] = field(default_factory=set)
    model_K: float | Callable[[TickVerdict], float] | None = None
    flowing: bool = True
    sigma_K: OutputSigmas | None = None
    history: list[TickVerdict] = field(default_factory=list)

    def run(self, seconds: float) -> list[TickVerdict]:
        cycles = self.sup.cycle_times_ns
        out: list[TickVerdict] = []
        end = self.t_ns + round(seconds * S)
        while self.t_ns < end:
            self.t_ns += BASE_NS
            for name, period in cycles.items():
                if self.t_ns % period == 0 and name not in self.mute:
                    usable = name not in self.corrupt
                    self.sup.on_frame(name, self.t_ns, usable, self.values[name] if usable else {})
            if self.t_ns % TICK_NS == 0:
                verdict = self.sup.on_tick(self.t_ns)
                if self.model_K is not None:
                    model = self.model_K(verdict) if callable(self.model_K) else self.model_K
                    check = ModelCheck(
                        model, self.flowing, True, 290.0, 400.0, sigma_K=self.sigma_K
                    )
                    verdict = self.sup.on_model(self.t_ns, check)
                out.append(verdict)
        self.history += out
        return out

    @property
    def last(self) -> TickVerdict:
        return self.history[-1]
