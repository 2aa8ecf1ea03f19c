"""`vtms-ecu config show`: the effective configuration and where each value came from.

The layers are the service's (see :mod:`vtms_ecu.config`): defaults < ``--config`` TOML file <
``VTMS_*`` environment < command line. ``--set FIELD=VALUE`` stands for a command-line option,
so that an operator can see what a ``vtms-ecu run`` with that option would use.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vtms_ecu.config import FIELDS, ServiceConfig, load_config
from vtms_ecu.errors import ConfigError


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("config", help="show the effective service configuration")
    actions = p.add_subparsers(dest="config_action", metavar="ACTION", required=True)
    show = actions.add_parser("show", help="print every option, its value and its source")
    add_config_file_option(show)
    add_set_option(
        show, "a command-line value for FIELD (repeatable); outranks file and environment"
    )
    show.add_argument("--json", action="store_true", help="print JSON instead of a table")
    show.set_defaults(run=run)


def add_config_file_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config",
        type=Path,
        metavar="FILE",
        help="TOML configuration file (e.g. /etc/vtms-ecu/vtms-ecu.toml)",
    )


def add_set_option(parser: argparse.ArgumentParser, help_text: str) -> None:
    """``--set FIELD=VALUE`` (repeatable) into ``args.set``; see :func:`parse_overrides`."""
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help=help_text)


def parse_overrides(items: list[str]) -> dict[str, object]:
    """``["channel=can0", ...]`` -> ``{"channel": "can0"}``; ConfigError naming a bad item."""
    overrides: dict[str, object] = {}
    for item in items:
        name, sep, value = item.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or not name:
            raise ConfigError(f"--set {item!r}: expected FIELD=VALUE")
        if name not in FIELDS:
            raise ConfigError(f"--set {item!r}: unknown field (known: {', '.join(FIELDS)})")
        overrides[name] = value
    return overrides


def describe(name: str, value: object) -> str:
    """A value as the operator reads it; None says what the service falls back to."""
    if value is None:
        return {
            "dbc": "none (the packaged contract DBC)",
            "vehicle": "none (the packaged reference vehicle)",
            "dt_s": "none (the vehicle file's step)",
            "state_file": "none (no persistence: cold starts)",
        }.get(name, "none")
    if isinstance(value, bool):
        return "true" if value else "false"
    return str(value)


def table(config: ServiceConfig) -> list[str]:
    rows = [(name, describe(name, value), source) for name, (value, source) in _items(config)]
    widths = [max(len(row[i]) for row in [("option", "value", "source"), *rows]) for i in (0, 1)]
    lines = [f"{'option':<{widths[0]}}  {'value':<{widths[1]}}  source"]
    lines += [f"{n:<{widths[0]}}  {v:<{widths[1]}}  {s}" for n, v, s in rows]
    return lines


def as_json(config: ServiceConfig) -> dict[str, dict[str, object]]:
    out: dict[str, dict[str, object]] = {}
    for name, (value, source) in _items(config):
        shown = str(value) if isinstance(value, Path) else value
        out[name] = {"value": shown, "source": source}
    return out


def _items(config: ServiceConfig) -> list[tuple[str, tuple[object, str]]]:
    return list(config.effective().items())


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config, cli=parse_overrides(args.set))
    if args.json:
        print(json.dumps(as_json(config), indent=2))
    else:
        print("\n".join(table(config)))
    return 0
