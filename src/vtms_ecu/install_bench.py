"""`vtms-ecu bench install`: what each install costs, measured in fresh virtual environments.

From a checkout (the source tree beside the imported package): the wheel is built once, then
installed into a new environment per role with pip, from the package index as a user would,
``vtms-ecu`` alone (the core) and ``vtms-ecu[EXTRA]`` for each extra. Figures per role:

* installed size: the environment's site-packages without pip and setuptools [MB]; for an
  extra, also what it adds to the core;
* import time: a fresh interpreter importing what the role uses (the daemon's modules for the
  core, the extra's libraries for an extra), minus a bare interpreter's start, median of 5 [s];
  and the peak RSS of that interpreter [MB];
* the CLI's help in the full install (``all``): ``vtms-ecu --help`` and ``run --help``.

Slow (minutes: several hundred MB are installed); ``--quick`` measures the core alone.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from vtms_ecu.benchmarking import Report
from vtms_ecu.errors import ConfigError

__all__ = ["ROLES", "run"]

#: Role -> (pip requirement suffix, the import statement a fresh interpreter times).
ROLES: dict[str, tuple[str, str]] = {
    "core": ("", "import vtms_ecu.service.daemon, vtms_ecu.service.core, vtms_ecu.cli.run"),
    "offline": ("[offline]", "import pandas, scipy.optimize, matplotlib.pyplot, tqdm"),
    "parquet": ("[parquet]", "import pyarrow.parquet"),
    "fleet": ("[fleet]", "import distributed"),
    "mf4": ("[mf4]", "import asammdf"),
    "metrics": ("[metrics]", "import prometheus_client"),
    "all": (
        "[all]",
        "import vtms_ecu.service.daemon, pandas, scipy.optimize, matplotlib.pyplot, tqdm,"
        " pyarrow.parquet, distributed, asammdf, prometheus_client",
    ),
}
#: What pip puts in every environment: not part of any role's size.
_TOOLING = ("pip", "setuptools", "_distutils_hack", "pkg_resources", "distutils-precedence.pth")
_REPEATS = 5
_MB = 1e6


def _checkout() -> Path:
    import vtms_ecu

    root = Path(vtms_ecu.__file__).resolve().parents[2]
    if not (root / "pyproject.toml").is_file():
        raise ConfigError("bench install measures from a checkout (pyproject.toml beside src/)")
    return root


def _site(venv: Path) -> Path:
    (site,) = (venv / "lib").glob("python3*/site-packages")
    return site


def _size_MB(site: Path) -> float:
    total = 0
    for entry in site.iterdir():
        if entry.name.startswith(_TOOLING):
            continue
        paths = entry.rglob("*") if entry.is_dir() else [entry]
        total += sum(p.stat().st_size for p in paths if p.is_file() and not p.is_symlink())
    return total / _MB


def _timed(argv: list[str]) -> tuple[float, float, float]:
    """(wall time [s], CPU time [s], peak RSS [MB]) of the command ``argv``, a fresh process.

    The CPU time (user + system) hardly depends on the load of a shared machine; wall does."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if status != 0:
        raise RuntimeError(f"{argv} failed ({status})")
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024  # kB on Linux


def _import_time(python: Path, statement: str) -> tuple[float, float, float]:
    """(wall, CPU) medians of the import beyond a bare interpreter's start [s], peak RSS [MB]."""
    bare = [_timed([str(python), "-c", "pass"]) for _ in range(_REPEATS)]
    runs = [_timed([str(python), "-c", statement]) for _ in range(_REPEATS)]
    wall = statistics.median(r[0] for r in runs) - statistics.median(r[0] for r in bare)
    cpu = statistics.median(r[1] for r in runs) - statistics.median(r[1] for r in bare)
    return wall, cpu, max(r[2] for r in runs)


def _install(work: Path, wheel: Path, role: str) -> Path:
    venv = work / role
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    python = venv / "bin" / "python"
    requirement = f"{wheel}{ROLES[role][0]}"
    subprocess.run(
        [str(python), "-m", "pip", "install", "-q", "--disable-pip-version-check", requirement],
        check=True,
    )
    return python


def run(quick: bool = False) -> Report:
    report = Report("install")
    root = _checkout()
    roles = ["core"] if quick else list(ROLES)
    with tempfile.TemporaryDirectory(prefix="vtms-install-bench-") as tmp:
        work = Path(tmp)
        subprocess.run(
            [sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w", str(work), str(root)],
            check=True,
        )
        (wheel,) = work.glob("vtms_ecu-*.whl")
        core_MB = 0.0
        for role in roles:
            python = _install(work, wheel, role)
            size = _size_MB(_site(python.parent.parent))
            wall, cpu, rss = _import_time(python, ROLES[role][1])
            if role == "core":
                core_MB = size
                report.check("core installed size", size, "MB", "<=", 100.0)
                report.figures["core import CPU time s (the daemon's modules)"] = round(cpu, 3)
            else:
                report.figures[f"{role} installed size MB (+ over core)"] = (
                    f"{size:.0f} (+{size - core_MB:.0f})"
                )
                report.figures[f"{role} import CPU time s"] = round(cpu, 3)
            report.figures[f"{role} import wall time s"] = round(wall, 3)
            report.figures[f"{role} import peak RSS MB"] = round(rss, 1)
            if role == "all":
                exe = str(python.parent / "vtms-ecu")
                for argv in (["--help"], ["run", "--help"], ["replay", "--help"]):
                    runs = [_timed([exe, *argv]) for _ in range(_REPEATS)]
                    name = f"vtms-ecu {' '.join(argv)} (all installed)"
                    cpu_s = statistics.median(r[1] for r in runs)
                    report.check(f"{name} CPU time", cpu_s, "s", "<=", 0.5)
                    report.figures[f"{name} wall time s"] = round(
                        statistics.median(r[0] for r in runs), 3
                    )
                    report.figures[f"{name} peak RSS MB"] = round(max(r[2] for r in runs), 1)
    return report
