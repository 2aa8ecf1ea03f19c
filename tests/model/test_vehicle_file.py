"""Vehicle files: every field validated, every error naming its field."""

from __future__ import annotations

import copy
import sys

import pytest

from vtms_ecu.errors import ConfigError
from vtms_ecu.vehicle import load_vehicle, reference_vehicle_path, vehicle_from_mapping

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


@pytest.fixture(scope="module")
def reference() -> dict:
    return tomllib.loads(reference_vehicle_path().read_text())


def test_reference_vehicle_loads_with_its_identity() -> None:
    v = load_vehicle()
    assert v.id == "peugeot-3008-hybrid4-2.0hdi"
    assert len(v.digest) == 64
    assert v.engine.displacement_m3 == pytest.approx(1.997e-3)
    assert v.dt_s == 0.1


def _set(data: dict, dotted: str, value: object) -> None:
    *path, last = dotted.split(".")
    node = data
    for key in path:
        node = node[int(key)] if key.isdigit() else node[key]
    if value is _DELETE:
        del node[last]
    else:
        node[last] = value


_DELETE = object()


@pytest.mark.parametrize(
    ("dotted", "value", "message"),
    [
        ("schema", "vtms_ecu.vehicle/9", "schema"),
        ("engine.displacement_l", -1.0, "engine.displacement_l"),
        ("engine.displacement_l", "two", "engine.displacement_l"),
        ("engine.fuel", "kerosene", "engine.fuel"),
        ("solids.valve_bridge.mass_kg", 0.0, "solids.valve_bridge.mass_kg"),
        ("solids.valve_bridge.mass_kgg", 1.0, "solids.valve_bridge.mass_kgg"),
        ("solids.crankcase.cp_J_per_kgK", _DELETE, "solids.crankcase.cp_J_per_kgK: missing"),
        ("coolant.volumes_l.head_jacket", float("nan"), "coolant.volumes_l.head_jacket"),
        ("conduction.0.a", "piston", "conduction[0].a"),
        ("convection.1.flow", "air", "convection[1].flow"),
        (
            "thermostat.heating_temps_degC",
            [90.0, 86.0, 96.0, 102.0],
            "thermostat.heating_temps_degC",
        ),
        ("thermostat.cooling_opening", [0.0, 0.5, 0.4, 1.0], "thermostat.cooling_opening"),
        ("thermostat.cooling_temps_degC", [90.0, 94.0, 100.0, 106.0], "cooling curve"),
        ("heat_input.split.fire_deck", 0.5, "heat_input.split"),
        ("heat_input.fuel_power_kW", [[0.0]], "heat_input.fuel_power_kW"),
        ("fan.switch_off_degC", 99.0, "fan.switch_off_degC"),
        ("pump.kind", "magnetic", "pump.kind"),
        ("driveline.gear_ratios", "six", "driveline.gear_ratios"),
        ("simulation.dt_s", 0.0, "simulation.dt_s"),
        ("radiatorr", {}, "radiatorr"),
    ],
)
def test_a_wrong_field_is_named(reference: dict, dotted: str, value: object, message: str) -> None:
    data = copy.deepcopy(reference)
    _set(data, dotted, value)
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        vehicle_from_mapping(data)


def test_unreadable_and_invalid_files(tmp_path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_vehicle(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("schema = [unclosed\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_vehicle(bad)


def test_a_user_adds_a_vehicle_by_writing_a_file(tmp_path) -> None:
    text = reference_vehicle_path().read_text()
    text = text.replace('id = "peugeot-3008-hybrid4-2.0hdi"', 'id = "my-variant"')
    text = text.replace("mass_kg = 62.0", "mass_kg = 70.0")
    path = tmp_path / "variant.toml"
    path.write_text(text)
    v = load_vehicle(path)
    ref = load_vehicle()
    assert v.id == "my-variant" and v.digest != ref.digest
    assert sum(v.thermal.capacity_J_per_K) == pytest.approx(
        sum(ref.thermal.capacity_J_per_K) + 8.0 * 500.0
    )


@pytest.mark.parametrize(
    "path", sorted(reference_vehicle_path().parent.glob("*.toml")), ids=lambda p: p.stem
)
def test_every_packaged_vehicle_file_loads_and_runs(path) -> None:
    from vtms_ecu.model.network import Inputs, Model, State

    vehicle = load_vehicle(path)
    model = Model(vehicle.thermal)
    state = State.uniform(293.15)
    for _ in range(600):  # a minute at part load: the file's maps and laws are usable
        state, _ = model.step(state, Inputs(210.0, 8.0e5, 15.0, 293.15, True), vehicle.dt_s)
    temps = state.temps_K
    assert all(293.15 <= t < 600.0 for t in temps), temps
