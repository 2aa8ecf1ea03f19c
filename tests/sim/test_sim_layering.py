"""The plant is not the model: sim/ never imports the model's network, laws or integrator."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import vtms_ecu.sim

SIM = Path(vtms_ecu.sim.__file__).parent
FORBIDDEN = (
    "vtms_ecu.model.network",
    "vtms_ecu.model.laws",
    "vtms_ecu.model.linalg",
    "vtms_ecu.model.simulate",
    "vtms_ecu.model.observer",
    "vtms_ecu.calibration",
)


def _imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


def test_no_module_of_sim_imports_the_model_physics():
    for path in SIM.glob("*.py"):
        bad = {m for m in _imports(path) if m.startswith(FORBIDDEN) or m.endswith(".Model")}
        assert not bad, f"{path.name} imports {bad}"


def test_a_plant_run_loads_neither_network_nor_laws():
    code = (
        "import sys; from vtms_ecu.vehicle import load_vehicle; "
        "from vtms_ecu.sim import run_route, ROUTES; "
        "run_route(load_vehicle(), ROUTES['urban'](), dt_s=1.0); "
        "print('\\n'.join(sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-W", "error", "-c", code], capture_output=True, text=True, check=True
    ).stdout.split()
    assert "vtms_ecu.sim.plant" in out  # the run did happen
    assert not {"vtms_ecu.model.network", "vtms_ecu.model.laws"} & set(out)


def test_no_thermal_number_of_the_vehicle_file_is_reused(vehicle):
    """The plant's materials, fluids, thermostat and fan are its own, not the file's."""
    from vtms_ecu.sim import layout, properties
    from vtms_ecu.sim.components import PlantParams

    th = vehicle.thermal
    p = PlantParams()
    ours = {
        "coolant density": properties.COOLANT_DENSITY_KG_M3,
        "coolant cp": properties.COOLANT_CP_J_PER_KGK,
        "oil density": properties.OIL_DENSITY_KG_M3,
        "oil cp": properties.OIL_CP_J_PER_KGK,
        "aluminium cp": layout.ALU[1],
        "iron cp": layout.IRON[1],
        "thermostat start": p.thermostat_start_K,
        "thermostat full": p.thermostat_full_K,
        "fan on": p.fan_on_K,
        "fan off": p.fan_off_K,
        "radiator face": p.radiator_face_m2,
    }
    theirs = {
        th.coolant.density_kg_m3, th.coolant.cp_J_per_kgK, th.oil.density_kg_m3,
        th.oil.cp_J_per_kgK, *th.thermostat.heating_temps_K, *th.thermostat.cooling_temps_K,
        th.fan.switch_on_K, th.fan.switch_off_K, th.radiator.face_area_m2,
        *(c for c in _solid_cps(vehicle)),
    }  # fmt: skip
    shared = {name for name, value in ours.items() if any(abs(value - t) < 1e-9 for t in theirs)}
    assert not shared


def _solid_cps(vehicle):
    import sys

    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib
    from pathlib import Path

    data = tomllib.loads(Path(vehicle.source).read_text())
    return [s["cp_J_per_kgK"] for s in data["solids"].values()]
