"""The documented Python API: every public name exists, imports lazily and is on docs/api.md."""

from __future__ import annotations

import importlib
import re
import subprocess
import sys
from pathlib import Path

import pytest

API_PAGE = Path(__file__).resolve().parents[2] / "docs" / "api.md"
PACKAGES = ("vtms_ecu.model", "vtms_ecu.replay", "vtms_ecu.calibration")


@pytest.mark.parametrize("name", PACKAGES)
def test_every_public_name_exists_and_is_documented(name) -> None:
    package = importlib.import_module(name)
    page = API_PAGE.read_text()
    section = page[page.index(f"## `{name}`") :]
    end = section.find("\n## ", 1)
    section = section if end < 0 else section[:end]
    for public in package.__all__:
        assert getattr(package, public) is not None
        assert re.search(rf"`{re.escape(public)}[`( ,]", section), f"{name}.{public} not in api.md"
    assert sorted(package.__all__) == sorted(set(package.__all__))
    # A name that is also a submodule would be the function or the module depending on what
    # was imported first.
    folder = Path(package.__file__).parent
    submodules = {p.stem for p in folder.glob("*.py")} | {p.name for p in folder.iterdir()}
    assert not set(package.__all__) & submodules


def test_playing_onto_a_bus_imports_no_pandas() -> None:
    code = (
        "import sys, vtms_ecu.replay as r; r.play; r.PlayOptions; sys.exit('pandas' in sys.modules)"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0
