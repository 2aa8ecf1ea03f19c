"""Effects a reduced thermal model typically lacks, as small optional extensions of the network.

Each effect is a frozen record of 1-3 parameter values plus the physics that uses them. An
effect acts in one of three ways:

- runtime terms: extra patterns of the step's linear system (a conductance from a node to a
  boundary temperature, or a heat source at a node) with weights evaluated each step from an
  `EffectContext`; `Model` adds them to its weight vector, so an effect costs nothing when
  none is configured;
- a static change of the parameters (`modify_params`), applied once when the model is built;
- a filter on a measured channel (`measure`): it changes what a sensor shows, not the network.

The weight functions use numpy ufuncs only, so the same code evaluates one step of `Model`
(floats) and a batch of parameter sets at once (arrays of shape (B,)): the context's fields and
the parameter values are then arrays.

Vehicle files list effects as `[[effects]]` tables (`name` plus the parameter keys below);
`parse_effects` validates them and `with_effects` folds them into `ThermalParams`.

Glossary of the context (SI units)
    temps                  node temperatures, indexable by node index (K)
    temp_ambient_K         ambient (under-hood inlet) air temperature
    vehicle_speed_m_s      vehicle speed
    engine_speed_rad_s     crankshaft speed (0 with the engine off)
    bmep_Pa                brake mean effective pressure
    fuel_power_W           fuel power from the map (0 with fuel cut off or the engine off)
    friction_W             friction heat of the base model at the current oil temperature
    mdot_coolant_kg_s      coolant pump flow
    c_heater_W_per_K       capacity rate of the coolant through the cabin-heater path
    opening                thermostat opening 0..1
    g_radiator_W_per_K     radiator node-to-air conductance (epsilon-NTU)
    fan_duty               fan duty 0..1
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from vtms_ecu.errors import ConfigError
from vtms_ecu.model.fields import Table
from vtms_ecu.model.linalg import FloatArray
from vtms_ecu.model.params import (
    BLOCK_JACKET,
    CRANKCASE,
    HEATER,
    N_NODES,
    OIL,
    RADIATOR,
    ThermalParams,
)

_N1 = N_NODES + 1
_ONE = N_NODES
KMH = 1.0 / 3.6
ZERO_DEGC_K = 273.15


class EffectContext:
    """What an effect may read during one step; floats in `Model.step`, arrays in a batch."""

    __slots__ = (
        "bmep_Pa",
        "c_heater_W_per_K",
        "engine_speed_rad_s",
        "fan_duty",
        "friction_W",
        "fuel_power_W",
        "g_radiator_W_per_K",
        "mdot_coolant_kg_s",
        "opening",
        "temp_ambient_K",
        "temps",
        "vehicle_speed_m_s",
    )

    def __init__(
        self,
        temps: Any,
        temp_ambient_K: Any,
        vehicle_speed_m_s: Any,
        engine_speed_rad_s: Any,
        bmep_Pa: Any,
        fuel_power_W: Any,
        friction_W: Any,
        mdot_coolant_kg_s: Any,
        c_heater_W_per_K: Any,
        opening: Any,
        g_radiator_W_per_K: Any,
        fan_duty: Any,
    ) -> None:
        self.temps = temps
        self.temp_ambient_K = temp_ambient_K
        self.vehicle_speed_m_s = vehicle_speed_m_s
        self.engine_speed_rad_s = engine_speed_rad_s
        self.bmep_Pa = bmep_Pa
        self.fuel_power_W = fuel_power_W
        self.friction_W = friction_W
        self.mdot_coolant_kg_s = mdot_coolant_kg_s
        self.c_heater_W_per_K = c_heater_W_per_K
        self.opening = opening
        self.g_radiator_W_per_K = g_radiator_W_per_K
        self.fan_duty = fan_duty


@dataclass(frozen=True)
class EffectParameter:
    """One parameter of an effect: its key in the vehicle file, bounds and a fit's start."""

    name: str
    lo: float
    hi: float
    start: float  # where a calibration starts the fit
    scale: float  # typical size: the optimiser's variable scale
    doc: str


@dataclass(frozen=True)
class Effect:
    """Base of the effects; subclasses declare what they use and where they act."""

    values: tuple[float, ...]

    name: ClassVar[str] = ""
    depends_on: ClassVar[tuple[str, ...]] = ()  # generic column or model state names
    acts_on: ClassVar[str] = ""  # node name (or the measurement of that node)
    parameters: ClassVar[tuple[EffectParameter, ...]] = ()
    has_terms: ClassVar[bool] = False  # runtime patterns and weights
    # Where the network's energy accounting books the heat the runtime terms put in (or take
    # out): "input" (heat input, like the wall heat and friction) or "rejected" (heat leaving
    # to a boundary, booked as rejected heat with the opposite sign). Effects with terms say.
    heat_role: ClassVar[str] = ""
    filters_measurement: ClassVar[bool] = False

    def __post_init__(self) -> None:
        if len(self.values) != len(self.parameters):
            raise ValueError(
                f"{self.name}: expected {len(self.parameters)} values, got {len(self.values)}"
            )
        for p, v in zip(self.parameters, self.values, strict=True):
            if not p.lo <= v <= p.hi:
                raise ValueError(f"{self.name}.{p.name}: {v!r} outside [{p.lo}, {p.hi}]")

    @classmethod
    def start(cls) -> Effect:
        """The effect at the values a fit starts from."""
        return cls(tuple(p.start for p in cls.parameters))

    def as_dict(self) -> dict[str, float]:
        return {p.name: v for p, v in zip(self.parameters, self.values, strict=True)}

    def patterns(self) -> list[FloatArray]:
        """Unscaled rows of L (the network divides by the capacities), one per weight."""
        return []

    def weights(self, ctx: EffectContext, values: Sequence[Any]) -> tuple[Any, ...]:
        """One weight per pattern; `values` are this effect's parameters (floats or arrays)."""
        return ()

    def modify_params(self, params: ThermalParams) -> ThermalParams:
        return params

    def measure(self, time_s: FloatArray, temp_K: FloatArray, values: Sequence[Any]) -> FloatArray:
        """What the sensor of `acts_on` shows for the node temperature `temp_K` (..., time)."""
        return temp_K


def _to_boundary(node: int) -> list[FloatArray]:
    """Patterns of a conductance G from `node` to a boundary: weights (G, G * T_boundary)."""
    diag = np.zeros((_N1, _N1))
    diag[node, node] = 1.0
    src = np.zeros((_N1, _N1))
    src[node, _ONE] = -1.0
    return [diag, src]


def _source(node: int) -> FloatArray:
    """Pattern of a heat source at `node`: weight Q [W]."""
    m = np.zeros((_N1, _N1))
    m[node, _ONE] = -1.0
    return m


@dataclass(frozen=True)
class SurfaceConvection(Effect):
    """Forced convection from the engine's outer surfaces to the under-hood air.

    The base model's ambient losses are natural convection and radiation: constant
    conductances. With the vehicle moving, ram air sweeps the block and sump, and the
    conductance grows with the air speed like a flat plate in turbulent cross flow,
    h ~ v ** 0.8. The effect adds G(v) = g_100kmh * (v / 100 km/h) ** 0.8 from the crankcase
    (block skirt, sump and bedplate: the largest exposed surface) to the ambient air.
    """

    name: ClassVar[str] = "surface_convection"
    depends_on: ClassVar[tuple[str, ...]] = ("vehicle_speed_kmh", "ambient_temp_degC", "crankcase")
    acts_on: ClassVar[str] = "crankcase"
    parameters: ClassVar[tuple[EffectParameter, ...]] = (
        EffectParameter(
            "g_100kmh_W_per_K", 0.0, 200.0, 5.0, 10.0, "forced-convection conductance at 100 km/h"
        ),
    )
    has_terms: ClassVar[bool] = True
    heat_role: ClassVar[str] = "rejected"

    def patterns(self) -> list[FloatArray]:
        return _to_boundary(CRANKCASE)

    def weights(self, ctx: EffectContext, values: Sequence[Any]) -> tuple[Any, ...]:
        v = np.maximum(ctx.vehicle_speed_m_s, 0.0) / (100.0 * KMH)
        g = values[0] * v**0.8
        return g, g * ctx.temp_ambient_K


@dataclass(frozen=True)
class CabinHeater(Effect):
    """The cabin heater core taking heat from the coolant in the heater path.

    With the blower on, the heater core passes the coolant's heat to the cabin air entering at
    ambient temperature (fresh-air mode). Its duty is limited both by the air side and by the
    coolant's capacity rate through the heater path: G = 1 / (1 / UA + 1 / (mdot_heater * cp)),
    zero when the pump stands. The climate control asks for heat as the cabin loses it: the
    air-side UA (blower speed, blend door) grows linearly as the ambient falls below 20 degC
    and is full at 0 degC and below; in summer the heater is off.
    """

    name: ClassVar[str] = "cabin_heater"
    depends_on: ClassVar[tuple[str, ...]] = ("heater", "ambient_temp_degC", "mdot_heater_kg_s")
    acts_on: ClassVar[str] = "heater"
    parameters: ClassVar[tuple[EffectParameter, ...]] = (
        EffectParameter("ua_W_per_K", 0.0, 1000.0, 10.0, 50.0, "heater core UA at <= 0 degC"),
    )
    has_terms: ClassVar[bool] = True
    heat_role: ClassVar[str] = "rejected"
    comfort_K: ClassVar[float] = ZERO_DEGC_K + 20.0
    full_K: ClassVar[float] = ZERO_DEGC_K

    def patterns(self) -> list[FloatArray]:
        return _to_boundary(HEATER)

    def weights(self, ctx: EffectContext, values: Sequence[Any]) -> tuple[Any, ...]:
        c_flow = ctx.c_heater_W_per_K
        demand = np.clip(
            (self.comfort_K - ctx.temp_ambient_K) / (self.comfort_K - self.full_K), 0.0, 1.0
        )
        ua = values[0] * demand
        g = ua * c_flow / (ua + c_flow + 1e-9)
        return g, g * ctx.temp_ambient_K


@dataclass(frozen=True)
class EgrCooler(Effect):
    """Heat of the cooled exhaust-gas recirculation entering the coolant at part load.

    EGR runs at low and medium load; the cooler passes a share of the recirculated exhaust
    enthalpy to the coolant that feeds the block. Modelled as a fixed share of the fuel power
    at part load, fading linearly from full at 6 bar BMEP to nothing at 10 bar (EGR closed at
    high load) and absent with the fuel cut off.
    """

    name: ClassVar[str] = "egr_cooler"
    depends_on: ClassVar[tuple[str, ...]] = ("bmep_bar", "engine_speed_rpm", "block_jacket")
    acts_on: ClassVar[str] = "block_jacket"
    parameters: ClassVar[tuple[EffectParameter, ...]] = (
        EffectParameter("share", 0.0, 0.3, 0.005, 0.02, "fuel power share into the coolant"),
    )
    has_terms: ClassVar[bool] = True
    heat_role: ClassVar[str] = "input"
    full_bmep_Pa: ClassVar[float] = 6.0e5
    closed_bmep_Pa: ClassVar[float] = 10.0e5

    def patterns(self) -> list[FloatArray]:
        return [_source(BLOCK_JACKET)]

    def weights(self, ctx: EffectContext, values: Sequence[Any]) -> tuple[Any, ...]:
        span = self.closed_bmep_Pa - self.full_bmep_Pa
        window = np.clip((self.closed_bmep_Pa - ctx.bmep_Pa) / span, 0.0, 1.0)
        return (values[0] * ctx.fuel_power_W * window,)


@dataclass(frozen=True)
class ColdOilFriction(Effect):
    """Friction beyond the viscosity law while the oil is cold.

    The base model raises FMEP with the oil viscosity to a power. Real engines lose more when
    cold (tight clearances before the parts expand, boundary lubrication in the ring pack,
    the oil pump's relief valve at high pressure). The effect adds heat to the oil: the base
    friction heat times `gain` at 20 degC oil, fading linearly to nothing at 80 degC.
    """

    name: ClassVar[str] = "cold_oil_friction"
    depends_on: ClassVar[tuple[str, ...]] = ("oil", "oil_temp_degC", "engine_speed_rpm")
    acts_on: ClassVar[str] = "oil"
    parameters: ClassVar[tuple[EffectParameter, ...]] = (
        EffectParameter("gain", 0.0, 5.0, 0.05, 0.3, "extra friction at 20 degC oil / base"),
    )
    has_terms: ClassVar[bool] = True
    heat_role: ClassVar[str] = "input"
    fade_K: ClassVar[float] = ZERO_DEGC_K + 80.0
    cold_K: ClassVar[float] = ZERO_DEGC_K + 20.0

    def patterns(self) -> list[FloatArray]:
        return [_source(OIL)]

    def weights(self, ctx: EffectContext, values: Sequence[Any]) -> tuple[Any, ...]:
        fade = np.clip((self.fade_K - ctx.temps[OIL]) / (self.fade_K - self.cold_K), 0.0, 1.0)
        return (values[0] * ctx.friction_W * fade,)


@dataclass(frozen=True)
class SensorLag(Effect):
    """A slow coolant sensor: the reading lags the coolant as a first-order element.

    A thermistor in a brass housing, screwed into a thick outlet casting, reads the coolant
    through its own thermal mass and contact resistance; the time constant grows to tens of
    seconds in a poorly placed pocket. Acts on the measurement of the engine-outlet node only.
    """

    name: ClassVar[str] = "sensor_lag"
    depends_on: ClassVar[tuple[str, ...]] = ("engine_outlet",)
    acts_on: ClassVar[str] = "engine_outlet"
    parameters: ClassVar[tuple[EffectParameter, ...]] = (
        EffectParameter("time_constant_s", 0.0, 600.0, 5.0, 20.0, "sensor time constant"),
    )
    filters_measurement: ClassVar[bool] = True

    def measure(self, time_s: FloatArray, temp_K: FloatArray, values: Sequence[Any]) -> FloatArray:
        return first_order_lag(time_s, temp_K, values[0])


@dataclass(frozen=True)
class AirRecirculation(Effect):
    """Air-path restriction: hot air recirculating through the front end at low speed.

    At standstill and crawling speed the grille's ram pressure is gone and part of the air the
    fan pushes through the radiator comes back round the cooling package from the engine bay,
    so the radiator breathes air warmer than ambient. The rise fades with vehicle speed:
    T_air = T_ambient + rise * exp(-v / 20 km/h). Acts on the radiator's air side.
    """

    name: ClassVar[str] = "air_recirculation"
    depends_on: ClassVar[tuple[str, ...]] = ("vehicle_speed_kmh", "fan_duty_pct", "radiator")
    acts_on: ClassVar[str] = "radiator"
    parameters: ClassVar[tuple[EffectParameter, ...]] = (
        EffectParameter("rise_K", 0.0, 60.0, 1.0, 5.0, "inlet air rise at standstill"),
    )
    has_terms: ClassVar[bool] = True
    heat_role: ClassVar[str] = "rejected"
    fade_speed_m_s: ClassVar[float] = 20.0 * KMH

    def patterns(self) -> list[FloatArray]:
        return [_source(RADIATOR)]

    def weights(self, ctx: EffectContext, values: Sequence[Any]) -> tuple[Any, ...]:
        fade = np.exp(-np.maximum(ctx.vehicle_speed_m_s, 0.0) / self.fade_speed_m_s)
        return (ctx.g_radiator_W_per_K * values[0] * fade,)


@dataclass(frozen=True)
class ThermostatHysteresis(Effect):
    """A wider thermostat hysteresis than the data sheet's.

    Friction in the wax element's guide and the spring's seat keeps the valve open while the
    coolant cools: the cooling curve lies further below the heating curve. The effect moves
    the cooling curve down by `extra_K` (the heating curve, and so the opening temperature,
    stays; the base calibration already shifts both).
    """

    name: ClassVar[str] = "thermostat_hysteresis"
    depends_on: ClassVar[tuple[str, ...]] = ("thermostat_opening", "engine_outlet")
    acts_on: ClassVar[str] = "engine_outlet"
    parameters: ClassVar[tuple[EffectParameter, ...]] = (
        EffectParameter("extra_K", 0.0, 20.0, 0.5, 2.0, "cooling curve moved down by"),
    )

    def modify_params(self, params: ThermalParams) -> ThermalParams:
        th = params.thermostat
        shifted = tuple(t - self.values[0] for t in th.cooling_temps_K)
        return dataclasses.replace(
            params, thermostat=dataclasses.replace(th, cooling_temps_K=shifted)
        )


EFFECTS: dict[str, type[Effect]] = {
    cls.name: cls
    for cls in (
        SurfaceConvection,
        CabinHeater,
        EgrCooler,
        ColdOilFriction,
        SensorLag,
        AirRecirculation,
        ThermostatHysteresis,
    )
}
"""The effect library: name -> class. The calibration loop tries each as a candidate."""


def first_order_lag(time_s: FloatArray, temp_K: FloatArray, tau_s: Any) -> FloatArray:
    """Exact response of a first-order sensor to a piecewise-linear input along the last axis.

    `temp_K` may be (..., n) with `tau_s` a scalar or broadcastable to temp_K[..., 0]; the
    sensor starts at the first input value. tau 0 returns the input.
    """
    y = np.asarray(temp_K, dtype=np.float64)
    tau = np.maximum(np.asarray(tau_s, dtype=np.float64), 1e-9)
    out = np.empty_like(y)
    out[..., 0] = y[..., 0]
    dts = np.diff(np.asarray(time_s, dtype=np.float64))
    state = y[..., 0].copy()
    for k, dt in enumerate(dts.tolist()):
        a = np.exp(-dt / tau)
        # For an input ramping from u0 to u1: y1 = u1 - s*tau + (y0 - u0 + s*tau) * a.
        slope_tau = (y[..., k + 1] - y[..., k]) * (tau / dt)
        state = y[..., k + 1] - slope_tau + (state - y[..., k] + slope_tau) * a
        out[..., k + 1] = state
    return out


def parse_effects(raw: object) -> tuple[Effect, ...]:
    """Validate the `[[effects]]` tables of a vehicle file into effect records."""
    if raw is None:
        return ()
    if not isinstance(raw, list) or not all(isinstance(x, Mapping) for x in raw):
        raise ConfigError("effects: expected an array of tables [[effects]]")
    out: list[Effect] = []
    for i, item in enumerate(raw):
        t = Table(item, f"effects[{i}]")
        name = t.string("name", tuple(EFFECTS))
        cls = EFFECTS[name]
        values = tuple(t.number(p.name, p.lo, p.hi) for p in cls.parameters)
        t.finish(ignore=("note", "depends_on", "acts_on", "uncertainty"))
        if any(e.name == name for e in out):
            raise ConfigError(f"effects[{i}].name: {name!r} is listed twice")
        out.append(cls(values))
    return tuple(out)


def with_effects(params: ThermalParams, effects: Sequence[Effect]) -> ThermalParams:
    """Parameters with the effects applied: static changes folded in, runtime terms attached."""
    if params.effects:
        raise ValueError("with_effects: the parameters already carry effects")
    for e in effects:
        params = e.modify_params(params)
    return dataclasses.replace(params, effects=tuple(effects))


def effect_table(effect: Effect) -> dict[str, object]:
    """The `[[effects]]` table of a vehicle file for one effect."""
    return {"name": effect.name, **effect.as_dict()}
