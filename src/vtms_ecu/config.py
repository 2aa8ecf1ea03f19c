"""The service configuration: one frozen, typed, validated object, layered from four sources.

Precedence, lowest first: the defaults below < a TOML file (``--config``) < ``VTMS_*``
environment variables < the command line. Every effective value remembers where it came from
(:attr:`ServiceConfig.sources`), for ``vtms-ecu config show``. A wrong value raises one
:class:`~vtms_ecu.errors.ConfigError` that names every wrong field and its source.

The TOML file holds the fields as top-level keys (``channel = "can0"``); relative paths in it
are relative to the file. Environment variables are the upper-case field names with the
prefix ``VTMS_`` (``VTMS_CHANNEL=can0``, ``VTMS_FD=1``); other ``VTMS_*`` variables are not
configuration (``VTMS_DATA_DIR`` belongs to the tests) and are ignored.

Fields
    interface       python-can interface (socketcan, virtual, pcan, ...)
    channel         interface channel (vcan0, can0, ...)
    fd              open the bus as CAN FD (the contract frames stay classic 8-byte frames)
    bitrate         nominal bit rate [bit/s]; used by interfaces that set it and by doctor
    dbc             DBC file (default: the packaged contract DBC)
    vehicle         vehicle file (default: the packaged reference vehicle)
    dt_s            model step [s] (default: the vehicle file's)
    state_file      where the model state is saved for a warm start (none: no persistence)
    save_period_s   how often the state is saved [s]
    log_level       debug | info | warning | error
    metrics         serve metrics (off by default)
    metrics_port    TCP port of the metrics endpoint
    metrics_address IP address the metrics endpoint listens on (loopback by default)
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

from vtms_ecu.errors import ConfigError
from vtms_ecu.safeio import MAX_CONFIG_BYTES, read_regular

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

__all__ = ["ENV_PREFIX", "LOG_LEVELS", "ServiceConfig", "load_config"]

ENV_PREFIX = "VTMS_"
LOG_LEVELS = ("debug", "info", "warning", "error")
DEFAULT_SOURCE = "default"


@dataclass(frozen=True)
class ServiceConfig:
    """Effective configuration of the service; build it with :func:`load_config`."""

    interface: str = "socketcan"
    channel: str = "vcan0"
    fd: bool = False
    bitrate: int = 500_000
    dbc: Path | None = None
    vehicle: Path | None = None
    dt_s: float | None = None
    state_file: Path | None = None
    save_period_s: float = 10.0
    log_level: str = "info"
    metrics: bool = False
    metrics_port: int = 9108
    metrics_address: str = "127.0.0.1"
    #: Field name -> where its value came from: "default", "file:PATH", "env:VTMS_X", "cli".
    sources: Mapping[str, str] = field(default_factory=dict, compare=False, repr=False)

    def effective(self) -> dict[str, tuple[object, str]]:
        """Field name -> (value, source), in declaration order."""
        return {
            name: (getattr(self, name), self.sources.get(name, DEFAULT_SOURCE)) for name in FIELDS
        }


def _string(raw: object, where: str) -> str:
    if not isinstance(raw, str) or not raw.strip():
        raise ValueError(f"expected a non-empty string, got {raw!r}")
    return raw.strip()


def _bool(raw: object, where: str) -> bool:
    if isinstance(raw, bool):
        return raw
    if isinstance(raw, str):
        text = raw.strip().lower()
        if text in ("1", "true", "yes", "on"):
            return True
        if text in ("0", "false", "no", "off"):
            return False
    raise ValueError(f"expected true or false, got {raw!r}")


def _int_in(lo: int, hi: int) -> Callable[[object, str], int]:
    def parse(raw: object, where: str) -> int:
        if isinstance(raw, bool):
            raise ValueError(f"expected an integer, got {raw!r}")
        if isinstance(raw, str):
            try:
                raw = int(raw.strip())
            except ValueError:
                raise ValueError(f"expected an integer, got {raw!r}") from None
        if not isinstance(raw, int):
            raise ValueError(f"expected an integer, got {raw!r}")
        if not lo <= raw <= hi:
            raise ValueError(f"{raw} outside [{lo}, {hi}]")
        return raw

    return parse


def _float_in(lo: float, hi: float, unit: str) -> Callable[[object, str], float]:
    def parse(raw: object, where: str) -> float:
        if isinstance(raw, bool):
            raise ValueError(f"expected a number, got {raw!r}")
        if isinstance(raw, str):
            try:
                raw = float(raw.strip())
            except ValueError:
                raise ValueError(f"expected a number, got {raw!r}") from None
        if not isinstance(raw, int | float) or not math.isfinite(raw):
            raise ValueError(f"expected a finite number, got {raw!r}")
        if not lo <= raw <= hi:
            raise ValueError(f"{raw:g} outside [{lo:g}, {hi:g}] {unit}".rstrip())
        return float(raw)

    return parse


def _path(raw: object, where: str) -> Path:
    if isinstance(raw, Path):
        return raw
    text = _string(raw, where)
    path = Path(text).expanduser()
    if where.startswith("file:") and not path.is_absolute():
        path = Path(where.removeprefix("file:")).parent / path
    return path


def _ip_address(raw: object, where: str) -> str:
    import ipaddress

    text = _string(raw, where).strip()
    try:
        return str(ipaddress.ip_address(text))
    except ValueError:
        raise ValueError(f"{raw!r} is not an IPv4 or IPv6 address") from None


def _log_level(raw: object, where: str) -> str:
    text = _string(raw, where).lower()
    if text not in LOG_LEVELS:
        raise ValueError(f"{raw!r} is not one of {', '.join(LOG_LEVELS)}")
    return text


# Field -> parser(raw value, source) -> typed value; None is accepted where the default is None.
_PARSERS: dict[str, Callable[[object, str], Any]] = {
    "interface": _string,
    "channel": _string,
    "fd": _bool,
    "bitrate": _int_in(1_000, 10_000_000),
    "dbc": _path,
    "vehicle": _path,
    "dt_s": _float_in(0.001, 10.0, "s"),
    "state_file": _path,
    "save_period_s": _float_in(0.05, 86_400.0, "s"),
    "log_level": _log_level,
    "metrics": _bool,
    "metrics_port": _int_in(1, 65_535),
    "metrics_address": _ip_address,
}
FIELDS: tuple[str, ...] = tuple(
    f.name for f in dataclasses.fields(ServiceConfig) if f.name != "sources"
)
assert set(FIELDS) == set(_PARSERS)
_OPTIONAL = frozenset(f.name for f in dataclasses.fields(ServiceConfig) if f.default is None)


def env_name(field_name: str) -> str:
    return ENV_PREFIX + field_name.upper()


def load_config(
    path: str | Path | None = None,
    env: Mapping[str, str] | None = None,
    cli: Mapping[str, object] | None = None,
) -> ServiceConfig:
    """Defaults < TOML file at ``path`` < ``VTMS_*`` in ``env`` (default os.environ) < ``cli``.

    ``cli`` maps field names to values given on the command line; None values are "not given".
    """
    layers: list[tuple[str, Mapping[str, object]]] = []
    problems: list[str] = []
    if path is not None:
        file_values = _read_toml(Path(path))
        where = f"file:{path}"
        for key in file_values:
            if key not in _PARSERS:
                problems.append(f"{key} ({where}): unknown field{_suggest(key)}")
        layers.append((where, {k: v for k, v in file_values.items() if k in _PARSERS}))
    environ = os.environ if env is None else env
    for name in FIELDS:
        if env_name(name) in environ:
            layers.append((f"env:{env_name(name)}", {name: environ[env_name(name)]}))
    if cli:
        unknown = sorted(set(cli) - set(_PARSERS))
        if unknown:
            raise ValueError(f"load_config: unknown command-line fields {unknown}")
        layers.append(("cli", {k: v for k, v in cli.items() if v is not None}))

    values: dict[str, object] = {}
    sources: dict[str, str] = {}
    for where, layer in layers:
        for name, raw in layer.items():
            try:
                values[name] = _parse(name, raw, where)
            except ValueError as exc:
                problems.append(f"{name} ({where}): {exc}")
                continue
            sources[name] = where
    if problems:
        raise ConfigError("invalid configuration: " + "; ".join(problems))
    for name in FIELDS:
        sources.setdefault(name, DEFAULT_SOURCE)
    return ServiceConfig(**values, sources=MappingProxyType(sources))  # type: ignore[arg-type]


def _parse(name: str, raw: object, where: str) -> object:
    if name in _OPTIONAL and (raw is None or (isinstance(raw, str) and raw.strip() == "")):
        return None
    return _PARSERS[name](raw, where)


def _read_toml(path: Path) -> dict[str, object]:
    try:
        text = read_regular(path, MAX_CONFIG_BYTES).decode("utf-8")
    except OSError as exc:
        raise ConfigError(f"config file {path}: cannot read ({exc.strerror or exc})") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"config file {path}: not UTF-8 text ({exc.reason})") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path}: not valid TOML ({exc})") from exc
    return data


def _suggest(key: str) -> str:
    close = difflib.get_close_matches(key, FIELDS, n=1)
    return f" (did you mean {close[0]}?)" if close else f" (known: {', '.join(FIELDS)})"
