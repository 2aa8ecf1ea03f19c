"""Strict reading of parameter tables: every field checked, every error names its field.

The vehicle file is data written by people; a typo must fail at load time with the
dotted path of the wrong key, never later inside the real-time loop.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from itertools import pairwise

from vtms_ecu.errors import ConfigError

# Unit suffixes accepted at the file edge and their conversion to SI (scale, offset).
UNIT_TO_SI: dict[str, tuple[float, float]] = {
    "degC": (1.0, 273.15),
    "rpm": (2.0 * math.pi / 60.0, 0.0),
    "bar": (1.0e5, 0.0),
    "kW": (1.0e3, 0.0),
    "kmh": (1.0 / 3.6, 0.0),
    "l": (1.0e-3, 0.0),
    "l_min": (1.0e-3 / 60.0, 0.0),
}


class Table:
    """A view on one TOML table that hands out validated values and notices leftovers."""

    def __init__(self, mapping: object, where: str) -> None:
        if not isinstance(mapping, Mapping):
            raise ConfigError(f"{where}: expected a table, got {type(mapping).__name__}")
        self._data: Mapping[str, object] = mapping
        self._where = where
        self._used: set[str] = set()

    def path(self, key: str) -> str:
        return f"{self._where}.{key}" if self._where else key

    def has(self, key: str) -> bool:
        return key in self._data

    def keys(self) -> list[str]:
        """The keys of the table, in file order."""
        return list(self._data)

    def raw(self, key: str) -> object:
        if key not in self._data:
            raise ConfigError(f"{self.path(key)}: missing")
        self._used.add(key)
        return self._data[key]

    def table(self, key: str) -> Table:
        return Table(self.raw(key), self.path(key))

    def optional_table(self, key: str) -> Table | None:
        return self.table(key) if key in self._data else None

    def number(
        self,
        key: str,
        lo: float = -math.inf,
        hi: float = math.inf,
        *,
        default: float | None = None,
        lo_open: bool = False,
        unit: str | None = None,
    ) -> float:
        """A finite number in [lo, hi] (in the file's unit), converted to SI when `unit` is set."""
        if key not in self._data and default is not None:
            return default
        value = self.raw(key)
        x = _as_float(value, self.path(key))
        if x < lo or x > hi or (lo_open and x == lo):
            bracket = "(" if lo_open else "["
            raise ConfigError(f"{self.path(key)}: {x!r} outside {bracket}{lo}, {hi}]")
        return to_si(x, unit)

    def integer(self, key: str, lo: int, hi: int, *, default: int | None = None) -> int:
        if key not in self._data and default is not None:
            return default
        value = self.raw(key)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{self.path(key)}: expected an integer, got {value!r}")
        if not lo <= value <= hi:
            raise ConfigError(f"{self.path(key)}: {value} outside [{lo}, {hi}]")
        return value

    def boolean(self, key: str, *, default: bool | None = None) -> bool:
        if key not in self._data and default is not None:
            return default
        value = self.raw(key)
        if not isinstance(value, bool):
            raise ConfigError(f"{self.path(key)}: expected true or false, got {value!r}")
        return value

    def string(
        self, key: str, choices: Sequence[str] | None = None, *, default: str | None = None
    ) -> str:
        if key not in self._data and default is not None:
            return default
        value = self.raw(key)
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{self.path(key)}: expected a non-empty string, got {value!r}")
        if choices is not None and value not in choices:
            raise ConfigError(f"{self.path(key)}: {value!r} is not one of {', '.join(choices)}")
        return value

    def numbers(
        self,
        key: str,
        lo: float = -math.inf,
        hi: float = math.inf,
        *,
        length: int | None = None,
        min_length: int = 1,
        increasing: bool = False,
        unit: str | None = None,
    ) -> tuple[float, ...]:
        """A list of finite numbers in [lo, hi], optionally strictly increasing (breakpoints)."""
        value = self.raw(key)
        where = self.path(key)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{where}: expected a list of numbers, got {value!r}")
        xs = tuple(_as_float(v, f"{where}[{i}]") for i, v in enumerate(value))
        if length is not None and len(xs) != length:
            raise ConfigError(f"{where}: expected {length} values, got {len(xs)}")
        if len(xs) < min_length:
            raise ConfigError(f"{where}: expected at least {min_length} values, got {len(xs)}")
        for i, x in enumerate(xs):
            if x < lo or x > hi:
                raise ConfigError(f"{where}[{i}]: {x!r} outside [{lo}, {hi}]")
        if increasing and any(b <= a for a, b in pairwise(xs)):
            raise ConfigError(f"{where}: breakpoints must be strictly increasing")
        return tuple(to_si(x, unit) for x in xs)

    def matrix(
        self,
        key: str,
        rows: int,
        cols: int,
        lo: float = -math.inf,
        hi: float = math.inf,
        *,
        unit: str | None = None,
    ) -> tuple[tuple[float, ...], ...]:
        value = self.raw(key)
        where = self.path(key)
        if not isinstance(value, list) or len(value) != rows:
            got = len(value) if isinstance(value, list) else type(value).__name__
            raise ConfigError(f"{where}: expected {rows} rows, got {got}")
        out = []
        for r, row in enumerate(value):
            if not isinstance(row, list) or len(row) != cols:
                raise ConfigError(f"{where}[{r}]: expected a row of {cols} numbers")
            vals = tuple(_as_float(v, f"{where}[{r}][{c}]") for c, v in enumerate(row))
            for c, x in enumerate(vals):
                if x < lo or x > hi:
                    raise ConfigError(f"{where}[{r}][{c}]: {x!r} outside [{lo}, {hi}]")
            out.append(tuple(to_si(x, unit) for x in vals))
        return tuple(out)

    def finish(self, ignore: Sequence[str] = ()) -> None:
        """Raise for keys nobody asked for: they are nearly always typos."""
        extra = sorted(set(self._data) - self._used - set(ignore))
        if extra:
            raise ConfigError(
                f"{self.path(extra[0])}: unknown key (known: {', '.join(sorted(self._used))})"
            )


def to_si(x: float, unit: str | None) -> float:
    if unit is None:
        return x
    scale, offset = UNIT_TO_SI[unit]
    return x * scale + offset


def _as_float(value: object, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise ConfigError(f"{where}: {x!r} is not finite")
    return x
