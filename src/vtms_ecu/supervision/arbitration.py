"""Arbitration between model and coolant sensor, and physical consistency of the state.

An engine ECU's coolant-sensor rationality monitor (the OBD P0116/P0117/P0118/P0125/P0128
kind) does not take a sensor's word against the energy balance. :class:`SensorArbiter` holds
the coolant sensor *suspect* (``CoolantSensorIrrational``: the observer stops correcting from
it, the engine-out output is the model's substitute) when

* **jump**: after a jump the rate check flagged, the new level is more than ``rejoin_K`` from
  the model's open-loop prediction (a coolant does not jump; a sensor or a sender does);
* **colder than the energy balance**: while fuel burns, the sensor reads more than
  ``cold_limit_K`` below the open-loop reference (:mod:`vtms_ecu.model.reference`: the
  network on the same inputs without corrections) for ``cold_debounce_s``, once the reference
  is warm (``reference_warm_K``): the coolant cannot stay cold, or cool faster than the
  radiator and the ambient allow, while the fuel's heat goes into it;
* **below ambient**: while fuel has burnt for ``warm_fuel_s``, the sensor reads below the
  ambient minus ``ambient_margin_K``.

The suspicion holds until the sensor agrees with the model again (within ``rejoin_K`` for
``rejoin_s``). A divergence of model and sensor (:mod:`~vtms_ecu.supervision.model_monitor`)
re-initialises the model from the sensor only when the sensor is consistent with the physics
(:meth:`SensorArbiter.believe`): it reads hotter than the model (a re-initialisation that errs
hot), no fuel burns (nothing to contradict it), or the reference is nearer to the sensor than
half the divergence (the energy balance sides with the sensor, not with the model). A sensor
caught after it could pull the corrected state (not after a jump, which the rate hold kept
from the observer) sends the state back to the reference.

:class:`StateChecks` tests the state every tick, each rule its own fault bit: the valve bridge
no colder than the head coolant it heats, the other wall-heated metal no colder than its
coolant (``metal_margin_K``), once fuel has burnt without a break for ``metal_settle_s`` (while
the engine stands the heat flows back from the coolant into the metal; after a restart the
wall heat needs a few of the metal's time constants to lead again); no node below ambient minus
``ambient_margin_K`` once fuel has burnt ``warm_fuel_s``. :func:`beyond_bounds` says which
published output lies more than ``sigma_factor`` sigma beyond its physical bound. Pure: time
comes in as ``t_ns``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from vtms_ecu.canio.faults import FaultFlag
from vtms_ecu.supervision.checks import Debounce

__all__ = [
    "ArbiterStatus",
    "ArbitrationParams",
    "SensorArbiter",
    "StateChecks",
    "StateFacts",
    "beyond_bounds",
]

_NS = 1_000_000_000


@dataclass(frozen=True)
class ArbitrationParams:
    """Thresholds of the arbitration and the state checks (reasons: docs/arbitration.md)."""

    #: The sensor agrees with the model within this: the sensor's tolerance (1 K OBD step) plus
    #: the open-loop model's error over a short suspicion.
    rejoin_K: float = 3.0
    rejoin_s: float = 10.0  # held this long: one agreeing frame is no evidence
    #: The sensor may read this far below the open-loop reference while fuel burns: the
    #: reference's own open-loop error over its horizon, measured on the five standard routes
    #: of the independent plant (at most 6.3 K, docs/arbitration.md), with room to spare.
    cold_limit_K: float = 10.0
    cold_debounce_s: float = 10.0
    #: The reference is judged from here on: the thermostat regulates, so its error is bounded.
    reference_warm_K: float = 343.15  # 70 degC
    #: Ambient sensor tolerance and the spread between the ambient sensor and the air the
    #: engine and radiator see (sun, heat soak at the front end).
    ambient_margin_K: float = 3.0
    #: After this much fuel burnt even a soaked engine at idle is above a rising ambient
    #: (docs/arbitration.md: the idle heat over the whole capacity).
    warm_fuel_s: float = 300.0
    #: Round-off and the observer's correction of metal nodes; a metal colder than its coolant
    #: under load needs heat flowing into the metal from the coolant, which nothing drives.
    metal_margin_K: float = 1.0
    #: The valve bridge's time constant is ~20 s at idle, a few seconds at load.
    metal_settle_s: float = 20.0
    sigma_factor: float = 3.0  # beyond this many sigma of its bound: never Valid


@dataclass(frozen=True, slots=True)
class ArbiterStatus:
    suspect: bool
    raised: bool  # suspicion began at this tick
    cleared: bool  # suspicion ended at this tick
    reason: str = ""
    #: The sensor dragged the corrected model before it was caught: go back to the reference.
    to_reference: bool = False


@dataclass
class SensorArbiter:
    """The coolant sensor against the model and the energy balance (module docstring)."""

    params: ArbitrationParams
    suspect: bool = field(init=False, default=False)
    reason: str = field(init=False, default="")
    _jumped: bool = field(init=False, default=False)
    _cold: Debounce = field(init=False)
    _agree_since_ns: int | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        self._cold = Debounce(round(self.params.cold_debounce_s * _NS), 0)

    def update(
        self,
        t_ns: int,
        sensor_K: float | None,
        jump_active: bool,
        model_K: float,
        reference_K: float | None,
        fuel_burning: bool,
        fuel_s: float,
        ambient_K: float,
    ) -> ArbiterStatus:
        """One tick. ``sensor_K``: the latest in-range reading (None: none usable, e.g. during
        the rate hold); ``model_K``: the model's engine-out before any correction."""
        p = self.params
        if jump_active:
            self._jumped = True
        if sensor_K is None:
            self._agree_since_ns = None
            return ArbiterStatus(self.suspect, False, False, self.reason)
        if self.suspect:
            if abs(sensor_K - model_K) <= p.rejoin_K:
                if self._agree_since_ns is None:
                    self._agree_since_ns = t_ns
                if t_ns - self._agree_since_ns >= round(p.rejoin_s * _NS):
                    self.suspect, self._jumped = False, False
                    self._cold.reset()
                    self._agree_since_ns = None
                    self.reason = (
                        f"coolant sensor agrees with the model again ({sensor_K:.1f} K vs "
                        f"{model_K:.1f} K)"
                    )
                    return ArbiterStatus(False, False, True, self.reason)
            else:
                self._agree_since_ns = None
            return ArbiterStatus(True, False, False, self.reason)
        why = ""
        jumped = False
        if self._jumped and not jump_active:
            self._jumped = False
            if abs(sensor_K - model_K) > p.rejoin_K:
                jumped = True  # the rate hold kept it from the observer: nothing dragged
                why = (
                    f"coolant sensor left the model after a jump ({sensor_K:.1f} K vs model "
                    f"{model_K:.1f} K)"
                )
        cold = (
            fuel_burning
            and reference_K is not None
            and reference_K > p.reference_warm_K
            and sensor_K < reference_K - p.cold_limit_K
        )
        if self._cold.update(t_ns, cold) and not why:
            why = (
                f"coolant sensor {sensor_K:.1f} K colder than the energy balance allows "
                f"(open-loop reference {reference_K:.1f} K, fuel burning)"
            )
        if not why and fuel_s >= p.warm_fuel_s and sensor_K < ambient_K - p.ambient_margin_K:
            why = f"coolant sensor {sensor_K:.1f} K below ambient {ambient_K:.1f} K, fuel burning"
        if why:
            self.suspect, self.reason = True, why
            self._agree_since_ns = None
            return ArbiterStatus(True, True, False, why, to_reference=not jumped)
        return ArbiterStatus(False, False, False, "")

    def believe(
        self, sensor_K: float, model_K: float, reference_K: float | None, fuel_burning: bool
    ) -> tuple[bool, str]:
        """May a divergence re-initialise the model from ``sensor_K``? (and why)."""
        if sensor_K >= model_K:
            return True, "sensor hotter than the model: the re-initialisation errs hot"
        if not fuel_burning:
            return True, "no fuel burning: no energy balance contradicts the sensor"
        if reference_K is None or abs(sensor_K - reference_K) < (model_K - sensor_K) / 2:
            ref = "none" if reference_K is None else f"{reference_K:.1f} K"
            return True, f"sensor consistent with the energy balance (open-loop reference {ref})"
        return False, (
            f"sensor {sensor_K:.1f} K against the energy balance (open-loop reference "
            f"{reference_K:.1f} K): the sensor is the suspect"
        )

    @property
    def jump_pending(self) -> bool:
        """A jump was flagged and its new level not judged yet."""
        return self._jumped and not self.suspect

    def accuse(self, reason: str) -> None:
        """Hold the sensor suspect (a divergence the physics sides with the model on)."""
        self.suspect, self.reason = True, reason
        self._agree_since_ns = None

    def reset(self) -> None:
        self.suspect, self.reason, self._jumped = False, "", False
        self._cold.reset()
        self._agree_since_ns = None


@dataclass(frozen=True, slots=True)
class StateFacts:
    """What the state checks need of one model step [K]."""

    valve_bridge_K: float
    head_coolant_K: float  # the coolant the valve bridge heats
    metal_lead_min_K: float  # min over wall-heated metal (valve bridge aside) of metal - coolant
    temp_min_K: float  # the coldest node


@dataclass(frozen=True)
class StateChecks:
    """The physical consistency rules on the state (module docstring); returns fault bits."""

    params: ArbitrationParams

    def faults(
        self,
        facts: StateFacts | None,
        fuel_burning: bool,
        fuel_s: float,
        ambient_K: float,
        burn_s: float = float("inf"),
    ) -> FaultFlag:
        """``fuel_s``: fuel burnt since the start [s]; ``burn_s``: without a break until now."""
        p = self.params
        f = FaultFlag(0)
        if facts is None or not fuel_burning:
            return f
        if burn_s >= p.metal_settle_s:
            if facts.valve_bridge_K < facts.head_coolant_K - p.metal_margin_K:
                f |= FaultFlag.VALVE_BRIDGE_BELOW_COOLANT
            if facts.metal_lead_min_K < -p.metal_margin_K:
                f |= FaultFlag.METAL_BELOW_COOLANT
        if fuel_s >= p.warm_fuel_s and facts.temp_min_K < ambient_K - p.ambient_margin_K:
            f |= FaultFlag.NODE_BELOW_AMBIENT
        return f


def beyond_bounds(
    values_K: tuple[float, float, float, float],
    sigmas_K: tuple[float, float, float, float] | None,
    head_coolant_K: float,
    ambient_K: float | None,
    fuel_burning: bool,
    sigma_factor: float,
    settled: bool = True,
) -> tuple[bool, bool, bool, bool]:
    """Per output (stagnant, valve bridge, engine-out model, oil), while fuel burns: more than
    ``sigma_factor`` sigma below the ambient (``ambient_K`` None: not warm enough yet for that
    bound), or, for the valve bridge, below the head coolant it heats at all: both come from
    the same state, and no uncertainty of the state makes heat flow from the coolant into the
    metal that the gas heats (once ``settled``: fuel burnt long enough since a restart). A NaN
    sigma counts as zero: no band is no excuse."""
    if not fuel_burning:
        return (False, False, False, False)
    sig = sigmas_K if sigmas_K is not None else (0.0, 0.0, 0.0, 0.0)
    out = []
    for value, s in zip(values_K, sig, strict=True):
        band = sigma_factor * (s if s == s else 0.0)
        out.append(ambient_K is not None and value < ambient_K - band)
    out[1] = out[1] or (settled and values_K[1] < head_coolant_K)
    return (out[0], out[1], out[2], out[3])
