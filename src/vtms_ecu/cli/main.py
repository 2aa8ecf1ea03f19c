"""`vtms-ecu`: one command, one module per subcommand (add_parser + run)."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import NamedTuple

from vtms_ecu.errors import VtmsError


class Subcommand(NamedTuple):
    module: str  # under vtms_ecu.cli
    summary: str  # the help line, listed without importing the module (a test keeps it equal)


# Modules are imported only when chosen, so that the daemon's start-up and every --help never
# pay for the offline tools' imports (scipy, pandas, matplotlib).
SUBCOMMANDS: dict[str, Subcommand] = {
    "simulate": Subcommand("simulate", "run the thermal model on a drive cycle (no CAN)"),
    "bench": Subcommand("bench", "benchmarks: figures compared with their targets"),
    "run": Subcommand("run", "run the daemon: inputs from CAN, virtual temperatures to CAN"),
    "monitor": Subcommand(
        "monitor", "live view of the service's outputs on a bus, decoded with the DBC"
    ),
    "vehicle": Subcommand(
        "vehicle", "simulate the vehicle: send EngineData, VehicleData, CoolantData on a bus"
    ),
    "demo": Subcommand(
        "demo", "the whole service in one process: a simulated vehicle, the daemon, a live view"
    ),
    "import": Subcommand(
        "import_", "turn a measured table (OBD-II, generic CSV) into a CAN log in the service's DBC"
    ),
    "state": Subcommand("state", "show or reset the stored model state (warm start)"),
    "replay": Subcommand(
        "replay", "replay CAN logs through the service (results table) or onto a bus (--to-bus)"
    ),
    "calibrate": Subcommand(
        "calibrate", "calibrate the model on recordings and search the effect library"
    ),
    "config": Subcommand("config", "show the effective service configuration"),
    "doctor": Subcommand(
        "doctor", "check the CAN interface, DBC, vehicle file, state directory and clock"
    ),
    "fleet": Subcommand("fleet", "replay and calibrate many recordings on a Dask cluster"),
    "completion": Subcommand("completion", "print a shell completion script (bash, zsh, tcsh)"),
    "sim": Subcommand(
        "sim", "the independent test plant: measured tables with reference channels and truth"
    ),
    "accuracy": Subcommand(
        "accuracy",
        "score the published virtual temperatures against reference channels (and truth)",
    ),
    # further subcommands: one line each
}

#: build_parser(ALL): every subcommand built in full (shell completion, tests).
ALL = "*"


def version() -> str:
    """The installed distribution's version (the package metadata is its only source)."""
    from vtms_ecu import __version__

    return __version__


class _VersionAction(argparse.Action):
    """``--version`` reads the metadata only when asked."""

    def __init__(self, option_strings: list[str], dest: str, **kwargs: object) -> None:
        super().__init__(option_strings, dest, nargs=0, help="show the version and exit")

    def __call__(self, parser: argparse.ArgumentParser, *args: object) -> None:
        print(f"vtms-ecu {version()}")
        parser.exit()


def build_parser(command: str | None = ALL) -> argparse.ArgumentParser:
    """The parser, with subcommand ``command`` built in full (ALL: every one; None: none, and
    ``--help`` lists them from :data:`SUBCOMMANDS` without importing their modules)."""
    parser = argparse.ArgumentParser(
        prog="vtms-ecu",
        description="Virtual ECU temperature sensors: a real-time engine thermal model on CAN.",
    )
    parser.add_argument("--version", action=_VersionAction)
    parser.add_argument(
        "--log-level",
        choices=("debug", "info", "warning", "error"),
        help="log level of every command (default: info; for run also log_level of its config)",
    )
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, entry in SUBCOMMANDS.items():
        if command in (ALL, name):
            module = importlib.import_module(f"vtms_ecu.cli.{entry.module}")
            module.add_parser(sub)
        else:
            sub.add_parser(name, help=entry.summary, add_help=False)
    return parser


def chosen_command(argv: Sequence[str]) -> str | None:
    """The subcommand named in ``argv`` (the first argument that is one), or None."""
    for arg in argv:
        if arg in SUBCOMMANDS:
            return arg
    return None


def _missing_extra(exc: ModuleNotFoundError, command: str | None) -> str | None:
    """The one-line error for a module of an extra that is not installed, or None."""
    from vtms_ecu.extras import MissingExtraError, extra_of

    extra = extra_of(exc.name or "")
    if extra is None:
        return None
    who = f"vtms-ecu {command}" if command else "vtms-ecu"
    return str(MissingExtraError(extra, exc.name or "", who))


def main(argv: Sequence[str] | None = None) -> int:
    args_list = list(argv) if argv is not None else sys.argv[1:]
    command = chosen_command(args_list)
    debug = "--debug" in (args_list[: args_list.index(command)] if command else args_list)
    try:
        parser = build_parser(command)
        args = parser.parse_args(args_list)
        from vtms_ecu.cli.logsetup import configure_logging

        configure_logging(args.log_level or "info")
        if args.command is None:
            parser.print_help()
            return 2
        from vtms_ecu.extras import require

        for extra in getattr(args, "requires", ()):  # a subcommand's install extras
            require(extra, f"vtms-ecu {args.command}")
        return int(args.run(args))
    except VtmsError as exc:
        if debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ModuleNotFoundError as exc:
        text = _missing_extra(exc, command)
        if text is None or debug:
            raise
        print(f"error: {text}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
