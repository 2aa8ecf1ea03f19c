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
