"""Benchmark reports: figures measured in one run, compared with their targets.

Each suite is a function `run(quick: bool) -> Report` registered in `vtms_ecu.cli.bench`.
The machine these run on is shared and noisy: suites quote medians and ratios from one run.
`Report.to_markdown` renders a report as the results file the documentation includes
(`vtms-ecu bench SUITE --write-docs docs/measured/SUITE.md`), so that no figure is re-typed.
"""

from __future__ import annotations

import datetime
import operator
import os
import platform
import subprocess
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

_OPS: dict[str, Callable[[float, float], bool]] = {
    "<=": operator.le,
    ">=": operator.ge,
    "<": operator.lt,
    ">": operator.gt,
    "==": operator.eq,
}


@dataclass(frozen=True)
class Check:
    name: str
    value: float
    unit: str
    op: str
    target: float

    @property
    def passed(self) -> bool:
        return _OPS[self.op](self.value, self.target)


@dataclass
class Report:
    suite: str
    figures: dict[str, object] = field(default_factory=dict)
    checks: list[Check] = field(default_factory=list)

    def check(self, name: str, value: float, unit: str, op: str, target: float) -> None:
        self.figures[name] = value
        self.checks.append(Check(name, float(value), unit, op, float(target)))

    @property
    def passed(self) -> bool:
        return all(c.passed for c in self.checks)

    def as_dict(self) -> dict[str, object]:
        return {
            "suite": self.suite,
            **self.figures,
            "checks": [
                {
                    "name": c.name,
                    "value": c.value,
                    "unit": c.unit,
                    "target": f"{c.op} {c.target:g}",
                    "passed": c.passed,
                }
                for c in self.checks
            ],
            "passed": self.passed,
            "machine": {
                "cpus": os.cpu_count(),
                "python": platform.python_version(),
                "processor": platform.machine(),
            },
        }

    def to_markdown(self, command: str, where: Path | None = None, quick: bool = False) -> str:
        """The report as a Markdown results file: how it was measured, then two tables.

        `command` is the command line that produced it; `where` the file written, inside the
        git checkout whose commit is named (left out outside a checkout); `quick`: a smoke
        run, said so.
        """
        machine = self.as_dict()["machine"]
        assert isinstance(machine, dict)
        when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d")
        lines = [
            f"<!-- written by `{command}"
            + (f" --write-docs {where}" if where is not None else "")
            + "`: rerun it to refresh, do not edit -->",
            "",
            f"Measured with `{command}` on {when}{_commit_phrase(where)}: "
            f"{machine['cpus']} CPUs ({machine['processor']}), Python {machine['python']}, "
            f"1-minute load average {os.getloadavg()[0]:.1f} at the end"
            + (" (a quick smoke run: not the figures)." if quick else "."),
        ]
        if self.checks:
            lines += ["", "| target | measured | required | verdict |", "|---|---:|---|---|"]
            lines += [
                f"| `{c.name}` | {f'{_cell(c.value)} {c.unit}'.strip()} | {c.op} {c.target:g} |"
                f" {'pass' if c.passed else '**FAIL**'} |"
                for c in self.checks
            ]
        checked = {c.name for c in self.checks}
        rest = [(k, v) for k, v in self.figures.items() if k not in checked]
        if rest:
            lines += ["", "| figure | value |", "|---|---:|"]
            lines += [f"| `{k}` | {_cell(v)} |" for k, v in rest]
        return "\n".join(lines) + "\n"


def _cell(value: object) -> str:
    """One table cell: 4 significant digits for floats, lists joined, no stray `|`."""
    if isinstance(value, float):
        text = f"{value:,.0f}" if abs(value) >= 1e4 else f"{value:.4g}"
    elif isinstance(value, list | tuple):
        text = ", ".join(_cell(v) for v in value)
    else:
        text = str(value)
    return text.replace("|", "\\|")


def _commit_phrase(where: Path | None) -> str:
    """' at commit abc1234' (+ ' with local changes to src/'), or '' outside a git checkout."""
    if where is None:
        return ""
    folder = where.resolve()
    while not folder.is_dir() and folder != folder.parent:
        folder = folder.parent
    try:
        head = subprocess.run(
            ["git", "-C", str(folder), "rev-parse", "--short=10", "HEAD"],
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
        top = subprocess.run(
            ["git", "-C", str(folder), "rev-parse", "--show-toplevel"],
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", top, "status", "--porcelain", "--untracked-files=no", "--", "src"],
            capture_output=True,
            text=True,
            check=True,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""
    return f" at commit `{head}`" + (" with local changes to src/" if dirty else "")
