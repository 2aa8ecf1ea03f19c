"""`vtms-ecu completion SHELL`: a completion script for bash, zsh or tcsh (through shtab).

The script is generated from the full parser, so it knows every subcommand and option; it is
static: completing costs the shell nothing, and nothing of vtms_ecu runs at each Tab.
"""

from __future__ import annotations

import argparse

SHELLS = ("bash", "zsh", "tcsh")


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "completion",
        help="print a shell completion script (bash, zsh, tcsh)",
        description="Prints a completion script for SHELL on stdout. bash: "
        "`vtms-ecu completion bash > ~/.local/share/bash-completion/completions/vtms-ecu`; "
        "zsh: `vtms-ecu completion zsh > ~/.zfunc/_vtms-ecu` (with ~/.zfunc in $fpath); "
        "see docs/install.md.",
    )
    p.add_argument("shell", choices=SHELLS)
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import shtab

    from vtms_ecu.cli.main import ALL, build_parser

    parser = build_parser(ALL)
    print(shtab.complete(parser, shell=args.shell), end="")
    return 0
