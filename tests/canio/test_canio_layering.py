"""canio stays a boundary layer: no model, no clock; the enums stay dependency-free."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import vtms_ecu.canio

CANIO = Path(vtms_ecu.canio.__file__).parent


def imported_in_a_fresh_interpreter(statement: str) -> set[str]:
    code = f"import sys; {statement}; print('\\n'.join(sys.modules))"
    result = subprocess.run(
        [sys.executable, "-W", "error", "-c", code], capture_output=True, text=True, check=True
    )
    return set(result.stdout.split())


def test_canio_never_imports_the_model():
    modules = imported_in_a_fresh_interpreter(
        "import vtms_ecu.canio.codec, vtms_ecu.canio.dbc, vtms_ecu.canio.e2e"
    )
    assert not {m for m in modules if m.startswith(("vtms_ecu.model", "vtms_ecu.service"))}


def test_the_enums_import_without_cantools():
    modules = imported_in_a_fresh_interpreter("import vtms_ecu.canio.faults")
    assert "cantools" not in modules
    assert "can" not in modules


def test_canio_reads_no_clock():
    clock_calls = {"time", "monotonic", "monotonic_ns", "perf_counter", "perf_counter_ns", "now"}
    for path in CANIO.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import | ast.ImportFrom):
                names = [a.name for a in node.names]
                module = getattr(node, "module", None) or ""
                assert "time" not in names and module not in {"time", "datetime"}, path.name
            if isinstance(node, ast.Attribute):
                assert node.attr not in clock_calls, f"{path.name}: {node.attr}"
