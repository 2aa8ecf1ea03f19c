"""Benchmark reports: figures measured in one run, compared with their targets.

Each suite is a function `run(quick: bool) -> Report` registered in `vtms_ecu.cli.bench`.
The machine these run on is shared and noisy: suites quote medians and ratios from one run.
"""

from __future__ import annotations

import operator
import os
import platform
from collections.abc import Callable
from dataclasses import dataclass, field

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
