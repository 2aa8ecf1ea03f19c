"""The core install for real: the wheel in a fresh environment with only its core dependencies.

The wheel is built from this checkout with the PEP 517 hook (offline, this environment's
setuptools, as tests/integration/test_deploy_vcan.py does) and installed with ``--no-deps``
into a new virtual environment. Its dependencies are what the wheel's own metadata requires
without an extra, closed over their requirements, taken from this environment: each such
distribution's top-level files are linked into a folder that a ``.pth`` line adds. So pandas,
scipy, matplotlib, pyarrow, Dask, asammdf and prometheus-client are absent there, as after
``pip install vtms-ecu`` on a fresh machine, and every command either works or says in one
line which extra brings what it needs.
"""

from __future__ import annotations

import importlib.metadata as md
import os
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest
from packaging.requirements import Requirement

REPO = Path(__file__).resolve().parents[2]
PIP = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
OFFLINE = "pip install 'vtms-ecu[offline]'"


def _core_closure(wheel_requires: list[str]) -> set[str]:
    """Distribution names required without an extra, recursively, in this environment."""
    seen: set[str] = set()
    todo = [r for r in wheel_requires if _needed(Requirement(r))]
    while todo:
        req = Requirement(todo.pop())
        name = req.name.lower().replace("_", "-")
        if name in seen:
            continue
        seen.add(name)
        todo.extend(r for r in (md.distribution(name).requires or []) if _needed(Requirement(r)))
    return seen


def _needed(req: Requirement) -> bool:
    return req.marker is None or req.marker.evaluate({"extra": ""})


@pytest.fixture(scope="module")
def core(tmp_path_factory) -> Path:
    """bin/ of a fresh environment holding the wheel and only its core dependencies."""
    work = tmp_path_factory.mktemp("core")
    source = work / "source"
    source.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, source / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    shutil.copytree(REPO / "src", source / "src", ignore=ignore)
    shutil.copytree(REPO / "dbc", source / "dbc")
    dist = work / "dist"
    hook = "import sys, setuptools.build_meta as b; b.build_wheel(sys.argv[1])"
    subprocess.run([sys.executable, "-c", hook, str(dist)], check=True, cwd=source,
                   capture_output=True)  # fmt: skip
    (wheel,) = dist.glob("vtms_ecu-*.whl")
    venv = work / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run([*PIP, "--python", str(python), "install", "--no-deps", "--no-index",
                    str(wheel)], check=True)  # fmt: skip
    requires = subprocess.check_output(
        [str(python), "-c", "import importlib.metadata as m;"
         "print('\\n'.join(m.distribution('vtms-ecu').requires))"], text=True,
    ).split("\n")  # fmt: skip
    deps = work / "core-deps"
    deps.mkdir()
    host = Path(sysconfig.get_paths()["purelib"])
    for name in _core_closure([r for r in requires if r.strip()]):
        for f in md.distribution(name).files or []:
            top = f.parts[0]
            if top != ".." and not (deps / top).exists() and (host / top).exists():
                (deps / top).symlink_to(host / top)
    scheme = "venv" if "venv" in sysconfig.get_scheme_names() else "posix_prefix"
    site = Path(sysconfig.get_path("purelib", scheme, vars={"base": str(venv)}))
    (site / "zz_core_dependencies.pth").write_text(f"{deps}\n")
    return venv / "bin"


def run(bin_dir: Path, *argv: str, env: dict[str, str] | None = None, cwd: Path | None = None):
    base = {k: v for k, v in os.environ.items() if k != "PYTHONPATH" and not k.startswith("VTMS_")}
    base.update(env or {})
    return subprocess.run([str(bin_dir / "vtms-ecu"), *argv], capture_output=True, text=True,
                          env=base, cwd=cwd, timeout=120)  # fmt: skip


def test_the_environment_has_the_core_only(core) -> None:
    code = (
        "import importlib.util as u, vtms_ecu, sys;"
        "print(vtms_ecu.__file__);"
        "print(*[m for m in ('numpy','can','cantools','e2e','shtab','pandas','scipy',"
        "'matplotlib','tqdm','pyarrow','distributed','asammdf','prometheus_client')"
        " if u.find_spec(m)])"
    )
    out = subprocess.check_output([str(core / "python"), "-c", code], text=True).split("\n")
    assert Path(out[0]).is_relative_to(core.parent)  # the wheel, not the checkout
    assert out[1].split() == ["numpy", "can", "cantools", "e2e", "shtab"]


def test_demo_runs_on_the_core_install(core) -> None:
    out = run(core, "demo", "--speed", "0", "--duration", "60")
    assert out.returncode == 0, out.stderr
    assert "demo finished: nedc, 60 s simulated" in out.stdout
    assert "Traceback" not in out.stderr


def test_every_help_and_the_core_commands_work(core, tmp_path) -> None:
    from vtms_ecu.cli.main import SUBCOMMANDS

    # Every --help in one interpreter of the core environment (as the console script runs).
    helps = (
        "import sys\nfrom vtms_ecu.cli.main import main\n"
        f"for argv in [[], *[[n] for n in {list(SUBCOMMANDS)!r}]]:\n"
        "    try:\n        main([*argv, '--help'])\n    except SystemExit as e:\n"
        "        assert e.code in (0, None), argv\n    print('ok', *argv)\n"
    )
    out = subprocess.run([str(core / "python"), "-c", helps], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("usage: vtms-ecu") == len(SUBCOMMANDS) + 1
    assert run(core, "--version").stdout.startswith("vtms-ecu ")
    assert "monitor" in run(core, "completion", "bash").stdout
    out = run(core, "config", "show", "--json")
    assert out.returncode == 0, out.stderr
    # Replay onto a bus needs no offline library (candump log, python-can's virtual bus).
    log = tmp_path / "in.log"
    log.write_text("(1700000000.000000) can0 100#0011223344556677\n"
                   "(1700000000.010000) can0 110#0011223344556677\n")  # fmt: skip
    out = run(core, "replay", str(log), "--to-bus", "-i", "virtual", "-c", "core-test")
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("sent 2 frames")


@pytest.mark.parametrize(
    ("argv", "extra", "module"),
    [
        (["replay", "{log}", "--out", "{tmp}/r.csv"], "offline", "pandas"),
        (["simulate", "--out", "{tmp}/sim"], "offline", "pandas"),
        (["import", "{tmp}/t.csv", "--preset", "generic", "--out", "{tmp}/x.log"], "offline",
         "pandas"),
        (["calibrate", "{tmp}/t.csv", "--vehicle", "v.toml", "--out", "{tmp}/c"], "offline",
         "pandas"),
        (["fleet", "replay", "{tmp}/t.csv", "--out", "{tmp}/f"], "offline", "pandas"),
        (["replay", "{tmp}/x.mf4", "--to-bus", "-i", "virtual"], "mf4", "asammdf"),
        (["run", "--interface", "virtual", "--duration", "0.2"], "metrics", "prometheus_client"),
    ],
    ids=["replay", "simulate", "import", "calibrate", "fleet", "mf4-log", "metrics"],
)  # fmt: skip
def test_a_command_whose_extra_is_missing_says_which_in_one_line(
    core, tmp_path, argv, extra, module
) -> None:
    log = tmp_path / "in.log"
    log.write_text("(1700000000.000000) can0 100#0011223344556677\n")
    (tmp_path / "x.mf4").write_bytes(b"MDF     4.10    ")
    args = [a.format(tmp=tmp_path, log=log) for a in argv]
    out = run(core, *args, env={"VTMS_METRICS": "1"} if extra == "metrics" else None)
    assert out.returncode == 2, out.stdout + out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1, out.stderr
    assert lines[0].startswith("error: vtms-ecu ") and f"needs {module}" in lines[0]
    assert lines[0].endswith(f"pip install 'vtms-ecu[{extra}]'")
