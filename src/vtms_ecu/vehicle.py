"""Vehicle files: one TOML file per vehicle holds every parameter of the model.

A user adds a vehicle by writing such a file (copy `vehicles/peugeot_3008_hybrid4.toml`).
Loading validates every field and names the wrong one.
"""

from __future__ import annotations

import hashlib
import sys
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from vtms_ecu.errors import ConfigError
from vtms_ecu.model.driver import DrivelineParams
from vtms_ecu.model.effects import parse_effects, with_effects
from vtms_ecu.model.fields import Table
from vtms_ecu.model.params import ThermalParams, thermal_params_from_mapping
from vtms_ecu.model.uncertainty import Uncertainty, uncertainty_from_table
from vtms_ecu.safeio import MAX_CONFIG_BYTES, read_regular

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

SCHEMA = "vtms_ecu.vehicle/1"
REFERENCE_VEHICLE = "peugeot_3008_hybrid4.toml"


@dataclass(frozen=True)
class EngineData:
    displacement_m3: float
    rated_power_W: float
    rated_speed_rad_s: float
    max_torque_Nm: float
    max_torque_speed_rad_s: float
    full_load_bmep_Pa: float
    fuel: str
    fuel_lhv_J_per_kg: float
    fuel_density_kg_m3: float
    stoichiometric_afr: float


@dataclass(frozen=True)
class Vehicle:
    id: str
    name: str
    source: str  # path or package resource it was read from
    digest: str  # sha256 of the file's bytes: the identity stored with saved state
    engine: EngineData
    thermal: ThermalParams
    driveline: DrivelineParams
    dt_s: float
    effects: tuple[dict[str, object], ...] = ()  # extensions added by calibration
    uncertainty: Uncertainty = field(default_factory=Uncertainty.default)


def reference_vehicle_path() -> Path:
    return Path(str(resources.files("vtms_ecu") / "vehicles" / REFERENCE_VEHICLE))


def load_vehicle(path: str | Path | None = None) -> Vehicle:
    """Read and validate a vehicle file; None means the packaged reference vehicle."""
    p = Path(path) if path is not None else reference_vehicle_path()
    try:
        raw = read_regular(p, MAX_CONFIG_BYTES)  # no FIFO, no device, nothing huge
    except OSError as exc:
        raise ConfigError(f"vehicle file {p}: cannot read ({exc.strerror or exc})") from exc
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"vehicle file {p}: not valid TOML ({exc})") from exc
    try:
        return vehicle_from_mapping(data, source=str(p), digest=hashlib.sha256(raw).hexdigest())
    except ConfigError as exc:
        raise ConfigError(f"vehicle file {p}: {exc}") from exc


def vehicle_from_mapping(
    data: dict[str, object], source: str = "<mapping>", digest: str = ""
) -> Vehicle:
    root = Table(data, "")
    schema = root.string("schema")
    if schema != SCHEMA:
        raise ConfigError(f"schema: {schema!r} is not supported (expected {SCHEMA!r})")
    v = root.table("vehicle")
    vid, name = v.string("id"), v.string("name")
    v.finish(ignore=("note",))
    e = root.table("engine")
    engine = EngineData(
        displacement_m3=e.number("displacement_l", 0.1, 20, unit="l"),
        rated_power_W=e.number("rated_power_kW", 1, 2000, unit="kW"),
        rated_speed_rad_s=e.number("rated_speed_rpm", 500, 15000, unit="rpm"),
        max_torque_Nm=e.number("max_torque_Nm", 1, 5000),
        max_torque_speed_rad_s=e.number("max_torque_speed_rpm", 500, 15000, unit="rpm"),
        full_load_bmep_Pa=e.number("full_load_bmep_bar", 1, 40, unit="bar"),
        fuel=e.string("fuel", ("diesel", "petrol")),
        fuel_lhv_J_per_kg=e.number("fuel_lower_heating_value_MJ_kg", 10, 60) * 1e6,
        fuel_density_kg_m3=e.number("fuel_density_kg_l", 0.5, 1.2) * 1e3,
        stoichiometric_afr=e.number("stoichiometric_air_fuel_ratio", 5, 20),
    )
    e.finish(ignore=("note",))
    sim = root.table("simulation")
    dt_s = sim.number("dt_s", 0.001, 10.0)
    sim.finish()
    thermal = thermal_params_from_mapping(root, engine.displacement_m3)
    driveline = DrivelineParams.from_mapping(root.raw("driveline"), where="driveline")
    effects_raw = root.raw("effects") if root.has("effects") else []
    if not isinstance(effects_raw, list) or not all(isinstance(x, dict) for x in effects_raw):
        raise ConfigError("effects: expected an array of tables [[effects]]")
    thermal = with_effects(thermal, parse_effects(effects_raw))  # model/effects.py
    uncertainty = uncertainty_from_table(root.optional_table("uncertainty"))
    root.finish()
    return Vehicle(
        id=vid,
        name=name,
        source=source,
        digest=digest,
        engine=engine,
        thermal=thermal,
        driveline=driveline,
        dt_s=dt_s,
        effects=tuple(effects_raw),
        uncertainty=uncertainty,
    )
