"""`vtms-ecu`: one command, one module per subcommand (add_parser + run)."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from vtms_ecu import __version__
from vtms_ecu.errors import VtmsError

# Subcommand name -> module under vtms_ecu.cli. Modules are imported only when chosen, so that
# the daemon's start-up never pays for the offline tools' imports (scipy, pandas, matplotlib).
SUBCOMMANDS: dict[str, str] = {
    "simulate": "simulate",
    "bench": "bench",
    "run": "run",
    "vehicle": "vehicle",
    "demo": "demo",
    "import": "import_",
    "state": "state",
    "replay": "replay",
    "calibrate": "calibrate",
    "config": "config",
    "doctor": "doctor",
    "fleet": "fleet",
    # further subcommands: one line each, "name": "module under vtms_ecu.cli"
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vtms-ecu",
        description="Virtual ECU temperature sensors: a real-time engine thermal model on CAN.",
    )
    parser.add_argument("--version", action="version", version=f"vtms-ecu {__version__}")
    parser.add_argument(
        "--log-level", default="info", choices=("debug", "info", "warning", "error")
    )
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = _chosen_command(sys.argv[1:] if _ARGV is None else _ARGV)
    for name, module in SUBCOMMANDS.items():
        if chosen in (None, name):
            mod = importlib.import_module(f"vtms_ecu.cli.{module}")
            mod.add_parser(sub)
        else:
            sub.add_parser(name, help=_HELP.get(name, ""), add_help=False)
    return parser


_ARGV: Sequence[str] | None = None
_HELP: dict[str, str] = {}


def _chosen_command(argv: Sequence[str]) -> str | None:
    for arg in argv:
        if arg in SUBCOMMANDS:
            return arg
    return None


def main(argv: Sequence[str] | None = None) -> int:
    global _ARGV
    _ARGV = list(argv) if argv is not None else sys.argv[1:]
    parser = build_parser()
    args = parser.parse_args(_ARGV)
    logging.basicConfig(
        level=getattr(logging, args.log_level.upper()),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return int(args.run(args))
    except VtmsError as exc:
        if args.debug:
            raise
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
