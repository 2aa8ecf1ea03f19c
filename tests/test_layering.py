"""The architecture picture of the README and docs/architecture.md is the code's: every package
and top-level module of vtms_ecu sits in one row, and each imports only from rows below it.

The rows are read from the picture itself (the first column of the fenced block after the
heading), so the picture cannot drift from the code without this test failing.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import vtms_ecu
from vtms_ecu.cli.bench import BENCHMARKS

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = Path(vtms_ecu.__file__).resolve().parent
SUITES = "bench suites"
# The benchmark suites measure everything below them; they are one unit wherever they live.
SUITE_MODULES = {"vtms_ecu.benchmarking"} | {v.split(":")[0] for v in BENCHMARKS.values()}


def picture(path: Path) -> str:
    """The fenced block of the architecture picture in a Markdown file."""
    text = path.read_text(encoding="utf-8")
    match = re.search(r"```text\n(  cli/.*?)```", text, re.DOTALL)
    assert match, f"{path.name}: no architecture picture (a ```text block starting with cli/)"
    return match.group(1)


def rows(block: str) -> list[set[str]]:
    """The names of each row, top first: the first column, names two spaces apart."""
    out = []
    for line in block.splitlines():
        line = line.strip()
        if not line or line.startswith("─"):
            continue
        names = re.split(r" {3,}", line, maxsplit=1)[0]
        out.append(set(re.split(r" {2,}", names)))
    return out


def unit_of(module: str) -> str | None:
    """'vtms_ecu.fleet.spec' -> 'fleet/', 'vtms_ecu.config' -> 'config.py'; None: the root."""
    if module in SUITE_MODULES:
        return SUITES
    parts = module.split(".")
    if len(parts) < 2:
        return None
    if (PACKAGE / parts[1]).is_dir():
        return parts[1] + "/"
    return parts[1] + ".py"


def module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported(path: Path, name: str) -> set[str]:
    """Every vtms_ecu module that `path` (module `name`) imports, anywhere in it (functions
    and TYPE_CHECKING blocks too)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            found.add(target)
            # `from vtms_ecu import calibration`: the names may be modules themselves.
            found |= {f"{target}.{a.name}" for a in node.names if _is_module(f"{target}.{a.name}")}
    return {m for m in found if m == "vtms_ecu" or m.startswith("vtms_ecu.")}


def _is_module(dotted: str) -> bool:
    rel = Path(*dotted.split(".")[1:]) if "." in dotted else Path()
    return (PACKAGE / rel).is_dir() or (PACKAGE / rel).with_suffix(".py").is_file()


def test_the_readme_and_the_architecture_page_show_the_same_picture() -> None:
    assert picture(ROOT / "README.md") == picture(ROOT / "docs" / "architecture.md")


def test_every_package_and_module_is_in_the_picture_once() -> None:
    layers = rows(picture(ROOT / "docs" / "architecture.md"))
    named = [n for row in layers for n in row]
    assert len(named) == len(set(named)), "a name in two rows"
    units = {unit_of(module_name(p)) for p in PACKAGE.rglob("*.py")} - {None}
    assert units == set(named), (
        f"in the code, not in the picture: {sorted(units - set(named))}; "
        f"in the picture, not in the code: {sorted(set(named) - units)}"
    )


def upward(path: Path, name: str, row_of: dict[str, int]) -> list[str]:
    """The imports of module `name` (file `path`) that go up or sideways in the picture."""
    source = unit_of(name)
    if source is None:
        return []
    wrong = []
    for target_module in sorted(imported(path, name)):
        target = unit_of(target_module)
        if target is None or target == source:
            continue
        same_top_row = row_of[source] == row_of[target] == 0  # cli and the suites share it
        if row_of[target] <= row_of[source] and not same_top_row:
            wrong.append(f"{name} ({source}) imports {target_module}")
    return wrong


def test_imports_only_go_down() -> None:
    layers = rows(picture(ROOT / "docs" / "architecture.md"))
    row_of = {n: i for i, row in enumerate(layers) for n in row}
    wrong = [w for p in sorted(PACKAGE.rglob("*.py")) for w in upward(p, module_name(p), row_of)]
    assert not wrong, "imports that go up or sideways:\n" + "\n".join(wrong)


def test_the_check_sees_an_import_that_goes_up(tmp_path: Path) -> None:
    layers = rows(picture(ROOT / "docs" / "architecture.md"))
    row_of = {n: i for i, row in enumerate(layers) for n in row}
    fake = tmp_path / "fake.py"
    fake.write_text("def f():\n    from ..service import core\n    from . import laws\n")
    assert upward(fake, "vtms_ecu.model.fake", row_of) == [
        "vtms_ecu.model.fake (model/) imports vtms_ecu.service",
        "vtms_ecu.model.fake (model/) imports vtms_ecu.service.core",
    ]
    fake.write_text("from vtms_ecu import canio, errors\n")
    assert upward(fake, "vtms_ecu.supervision.fake", row_of) == []
    assert upward(fake, "vtms_ecu.errors", row_of) == [
        "vtms_ecu.errors (errors.py) imports vtms_ecu.canio"
    ]
