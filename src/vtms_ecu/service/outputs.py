"""The published frames of :class:`~vtms_ecu.service.core.ServiceCore`.

``VirtualTemps`` carries the virtual temperatures (clamped to their DBC range, the valve bridge
with the supervision's fallback margin: in FALLBACK it errs hot), ``VirtualTempStatus`` the
qualifiers, service mode, fault flags and loop lag, ``VirtualTempSigma`` the 1-sigma of each
temperature as published (the margin included: sqrt(sigma^2 + margin^2) is the RMS error of a
value that errs hot by the margin; ``NotAvailable`` while there is none). Each is sent at its
DBC cycle time, on the tick grid, with its E2E counter and CRC set by the encoder.
"""

from __future__ import annotations

import logging
import math
from collections.abc import MutableMapping
from dataclasses import dataclass

import can
from cantools.database import Database

from vtms_ecu.canio.codec import EncodeError, FrameEncoder, make_encoder
from vtms_ecu.canio.dbc import OUTPUT_MESSAGES, SIGMA_SIGNALS, cycle_time_ns, not_available_value
from vtms_ecu.canio.faults import FaultFlag
from vtms_ecu.canio.units import ZERO_DEGC_K, K_to_degc
from vtms_ecu.errors import ConfigError, DbcError
from vtms_ecu.model.network import State
from vtms_ecu.model.params import ENGINE_OUTLET, HEAD_JACKET, OIL, VALVE_BRIDGE
from vtms_ecu.supervision.sigma import NOT_AVAILABLE, OutputSigmas
from vtms_ecu.supervision.supervisor import TickVerdict

from .logfmt import RateLimiter

__all__ = ["OUTPUT_NODES", "QUALIFIED_SIGNALS", "SIGMA_OF", "OutputFrames"]

_NS = 1_000_000_000
_MS_PER_NS = 1e-6
_LOOP_LAG_MAX_MS = 6553.5

#: Published virtual temperatures: SI name -> (model node, DBC signal).
OUTPUT_NODES: dict[str, tuple[int, str]] = {
    "temp_stagnant_coolant_K": (HEAD_JACKET, "StagnantCoolantTemp"),
    "temp_valve_bridge_K": (VALVE_BRIDGE, "ValveBridgeTemp"),
    "temp_coolant_engine_out_model_K": (ENGINE_OUTLET, "CoolantTempEngineOutModel"),
    "temp_oil_K": (OIL, "OilTempModel"),
}
#: The qualified temperatures: field of :class:`~vtms_ecu.supervision.supervisor.Qualifiers`
#: -> DBC signal; its qualifier is published as signal ``<signal>Qual``.
QUALIFIED_SIGNALS: dict[str, str] = {
    "stagnant_coolant": "StagnantCoolantTemp",
    "valve_bridge": "ValveBridgeTemp",
    "coolant_engine_out_model": "CoolantTempEngineOutModel",
    "oil": "OilTempModel",
}
#: Field of :class:`~vtms_ecu.supervision.sigma.OutputSigmas` -> its DBC sigma signal.
SIGMA_OF: dict[str, str] = {qf: SIGMA_SIGNALS[sig] for qf, sig in QUALIFIED_SIGNALS.items()}
_VALVE_BRIDGE = tuple(QUALIFIED_SIGNALS).index("valve_bridge")


@dataclass
class _Output:
    encoder: FrameEncoder
    cycle_ns: int
    counter_key: str
    next_due_ns: int | None = None


class OutputFrames:
    """Encoder and schedule of every output message, on a tick grid of ``period_ns``.

    A cycle time that the tick period does not divide is a :class:`ConfigError`.
    """

    def __init__(self, db: Database, period_ns: int) -> None:
        self._outputs: dict[str, _Output] = {}
        for name in OUTPUT_MESSAGES:
            self._outputs[name] = _Output(
                make_encoder(db, name), cycle_time_ns(db, name), f"tx.{name}"
            )
        for name, out in self._outputs.items():
            if out.cycle_ns % period_ns:
                raise ConfigError(
                    f"dt_s: {period_ns / _NS:g} s does not divide the {out.cycle_ns / 1e6:g} ms "
                    f"cycle time of {name}"
                )
        temps_message = db.get_message_by_name("VirtualTemps")
        #: DBC range of each published temperature [degC]; a state beyond it is invalid.
        self._ranges = {s.name: (float(s.minimum), float(s.maximum)) for s in temps_message.signals}
        #: (node, lowest, highest) published temperature [K] of each output node.
        self.published_bounds_K = tuple(
            (node, *(b + ZERO_DEGC_K for b in self._ranges[signal]))
            for node, signal in OUTPUT_NODES.values()
        )
        sigma_message = db.get_message_by_name("VirtualTempSigma")
        self._sigma_names = tuple(SIGMA_OF.values())  # OutputSigmas order
        signals = {sig.name: sig for sig in sigma_message.signals}
        self._sigma_max = tuple(float(signals[n].maximum) for n in self._sigma_names)
        na = [not_available_value(signals[n]) for n in self._sigma_names]
        if any(x is None for x in na):
            raise DbcError("VirtualTempSigma: every sigma needs a NotAvailable value")
        self._sigma_na = tuple(float(x) for x in na if x is not None)
        self._sigma_values: dict[str, float] = dict.fromkeys(self._sigma_names, 0.0)

    @property
    def counter_keys(self) -> tuple[str, ...]:
        """The frames-sent counter of each output message (``tx.<Msg>``)."""
        return tuple(out.counter_key for out in self._outputs.values())

    @staticmethod
    def published_sigmas(model_K: list[float] | None, verdict: TickVerdict) -> OutputSigmas:
        """The sigmas of the published temperatures (OutputSigmas order) from the model's
        (None: not available), the valve bridge's with the verdict's margin."""
        if model_K is None:
            return NOT_AVAILABLE
        margin = verdict.valve_bridge_margin_K
        if margin:
            model_K = list(model_K)
            model_K[_VALVE_BRIDGE] = math.hypot(model_K[_VALVE_BRIDGE], margin)
        return OutputSigmas(*model_K)

    @staticmethod
    def published_temps(state: State | None, verdict: TickVerdict) -> dict[str, float]:
        """The temperatures to publish by SI name: the cold-start estimate before the model
        runs, else the model's, the valve bridge with the verdict's margin."""
        if state is None:
            return {name: verdict.initial_temp_K for name in OUTPUT_NODES}
        temps = state.temps_K
        out = {name: float(temps[node]) for name, (node, _signal) in OUTPUT_NODES.items()}
        out["temp_valve_bridge_K"] += verdict.valve_bridge_margin_K  # in FALLBACK: errs hot
        return out

    def due(
        self,
        t_ns: int,
        verdict: TickVerdict,
        temps_K: dict[str, float],
        sigmas_K: OutputSigmas,
        faults: FaultFlag,
        lag_ns: int,
        count: MutableMapping[str, int],
        limiter: RateLimiter,
    ) -> list[can.Message]:
        """The frames due at ``t_ns``, stamped ``t_ns``; counts each (and each encode error:
        never fatal) in ``count``. ``faults`` are ORed into the verdict's."""
        frames: list[can.Message] = []
        for name, out in self._outputs.items():
            if out.next_due_ns is not None and t_ns < out.next_due_ns:
                continue
            due = t_ns if out.next_due_ns is None else out.next_due_ns + out.cycle_ns
            out.next_due_ns = due if due > t_ns else t_ns + out.cycle_ns
            try:
                payload = out.encoder.encode(
                    self._values(name, verdict, temps_K, sigmas_K, faults, lag_ns)
                )
            except EncodeError as exc:  # cannot happen with clamped values; never fatal
                count["tx.encode_error"] += 1
                limiter.log(
                    logging.ERROR, ("encode", name), t_ns, "encode_error", message=name, error=exc
                )
                continue
            count[out.counter_key] += 1
            frames.append(
                can.Message(
                    timestamp=t_ns / _NS,
                    arbitration_id=out.encoder.frame_id,
                    is_extended_id=out.encoder.is_extended,
                    data=payload,
                )
            )
        return frames

    def _values(
        self,
        name: str,
        verdict: TickVerdict,
        temps_K: dict[str, float],
        sigmas_K: OutputSigmas,
        faults: FaultFlag,
        lag_ns: int,
    ) -> dict[str, float]:
        if name == "VirtualTemps":
            return {
                signal: _clamp_degc(temps_K[si], self._ranges[signal])
                for si, (_node, signal) in OUTPUT_NODES.items()
            }
        if name == "VirtualTempSigma":
            values = self._sigma_values
            for signal, sigma, hi, na in zip(
                self._sigma_names, sigmas_K, self._sigma_max, self._sigma_na, strict=True
            ):
                # NaN: not available; a larger sigma than the field holds is the field's top.
                values[signal] = na if sigma != sigma else min(sigma, hi)
            return values
        q = verdict.qualifiers
        return {
            **{f"{signal}Qual": int(getattr(q, qf)) for qf, signal in QUALIFIED_SIGNALS.items()},
            "ServiceMode": int(verdict.mode),
            "FaultFlags": int(verdict.faults | faults),
            "LoopLag": min(round(lag_ns * _MS_PER_NS, 1), _LOOP_LAG_MAX_MS),
        }


def _clamp_degc(temp_K: float, bounds: tuple[float, float]) -> float:
    return min(max(K_to_degc(temp_K), bounds[0]), bounds[1])
