"""Vehicle-file quantities within physical ranges: 1e-300 of anything positive is a
ConfigError naming the key (issue 23, 3: mass_kg = 1e-300 passed and a replay never ended)."""

from __future__ import annotations

import copy
import sys

import pytest

from vtms_ecu.errors import ConfigError
from vtms_ecu.vehicle import reference_vehicle_path, vehicle_from_mapping

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

#: Every quantity that must be positive, by its dotted path (as the error names it).
POSITIVE = [
    "solids.valve_bridge.mass_kg",
    "solids.fire_deck.mass_kg",
    "coolant.volumes_l.head_jacket",
    "conduction.0.conductance_W_per_K",
    "convection.0.mdot_ref_kg_s",
    "pump.max_flow_l_min",
    "oil_pump.flow_at_1000rpm_l_min",
    "oil_pump.max_flow_l_min",
    "thermostat.time_constant_s",
    "thermostat.radiator_share_full_open",
    "radiator.ua_air_ref_W_per_K",
    "radiator.mdot_air_ref_kg_s",
    "radiator.ua_coolant_ref_W_per_K",
    "radiator.mdot_coolant_ref_kg_s",
    "radiator.face_area_m2",
    "driveline.vehicle_mass_kg",
    "driveline.frontal_area_m2",
    "driveline.wheel_radius_m",
    "driveline.driveline_efficiency",
    "driveline.displacement_cm3",
]


@pytest.fixture(scope="module")
def reference() -> dict:
    return tomllib.loads(reference_vehicle_path().read_text())


def _set(data: dict, dotted: str, value: object) -> None:
    *path, last = dotted.split(".")
    node = data
    for key in path:
        node = node[int(key)] if key.isdigit() else node[key]
    node[last] = value


@pytest.mark.parametrize("dotted", POSITIVE)
def test_a_vanishing_quantity_is_an_error_naming_it(reference, dotted) -> None:
    data = copy.deepcopy(reference)
    _set(data, dotted, 1e-300)
    name = dotted.split(".")[-1]
    with pytest.raises(ConfigError, match=rf"{name}: 1e-300 outside") as err:
        vehicle_from_mapping(data)
    section = dotted.split(".")[0]
    assert section in str(err.value)


def test_the_reference_and_packaged_vehicles_are_inside_the_ranges(reference) -> None:
    vehicle_from_mapping(copy.deepcopy(reference))  # no ConfigError


@pytest.mark.parametrize("kind", ["fifo", "symlink to /dev/zero"])
def test_vehicle_and_config_files_are_regular_files(tmp_path, kind) -> None:
    import os

    from vtms_ecu.config import load_config
    from vtms_ecu.vehicle import load_vehicle

    path = tmp_path / "x.toml"
    if kind == "fifo":
        os.mkfifo(path)  # would block for ever
    else:
        path.symlink_to("/dev/zero")  # would fill memory
    with pytest.raises(ConfigError, match="not a regular file"):
        load_vehicle(path)
    with pytest.raises(ConfigError, match="not a regular file"):
        load_config(path)
