"""The documentation: its command lines are real, its figures come from the benchmarks, it builds.

Every `vtms-ecu ...` line in a code block of the README, docs/ and deploy/README.md parses with
the CLI's own parser (vtms_ecu.cli.main) and names only options that exist, spelt in full; a
usage synopsis (`[--opt X]`, `ARG...`) names only options that exist. The cheap examples really
run, in a temporary directory: help, `config show`, `doctor`, `demo` (shortened), `vehicle` (on
the virtual bus, one second) and `simulate`.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib.util
import io
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest

from vtms_ecu.cli import main as cli
from vtms_ecu.cli.bench import BENCHMARKS

ROOT = Path(__file__).resolve().parents[1]
DOC_FILES = sorted(
    [ROOT / "README.md", ROOT / "deploy" / "README.md", *(ROOT / "docs").rglob("*.md")]
)
README_MAX_LINES = 300  # a front door: the rest belongs in docs/
SHELL_OPERATORS = {"&&", "||", ";", "|"}
# Options whose value is a file the command reads: a missing one is a clean `error:` line.
INPUT_OPTIONS = {"--config", "--vehicle", "--dbc"}


@dataclass(frozen=True)
class Example:
    where: str  # file:line
    words: tuple[str, ...]  # after `vtms-ecu`
    synopsis: bool  # a usage line with placeholders, not a runnable command

    def __str__(self) -> str:
        return f"{self.where}: vtms-ecu {' '.join(self.words)}"


def code_blocks(text: str) -> list[tuple[int, list[str], bool]]:
    """(first line number, lines, is output) of every fenced or indented code block; a
    ```text block shows output or a usage synopsis, never a command to run as it stands."""
    blocks: list[tuple[int, list[str], bool]] = []
    lines = text.splitlines()
    i = 0
    while i < len(lines):
        line = lines[i]
        if line.lstrip().startswith("```"):
            j = i + 1
            while j < len(lines) and not lines[j].lstrip().startswith("```"):
                j += 1
            blocks.append((i + 2, lines[i + 1 : j], line.strip() == "```text"))
            i = j + 1
        elif line.startswith("    ") and line.strip() and (i == 0 or not lines[i - 1].strip()):
            j = i
            while j < len(lines) and (lines[j].startswith("    ") or not lines[j].strip()):
                j += 1
            blocks.append((i + 1, [x[4:] for x in lines[i:j]], False))
            i = j
        else:
            i += 1
    return blocks


def commands(path: Path) -> list[Example]:
    out = []
    for first, block, output in code_blocks(path.read_text(encoding="utf-8")):
        k = 0
        while k < len(block):
            number, line = first + k, block[k].strip()
            k += 1
            while line.endswith("\\") and k < len(block):  # shell continuation
                line = line[:-1] + " " + block[k].strip()
                k += 1
            if not re.search(r"(^|[\s/])vtms-ecu\s", line):
                continue
            synopsis = line.startswith("vtms-ecu ") and bool(
                re.search(r"\[|\.\.\.|\w\|\w| \| ", line)
            )
            if output and not synopsis:  # a line of a command's output
                continue
            if synopsis:  # its indented continuation lines belong to it
                while k < len(block) and block[k].startswith("  ") and block[k].strip():
                    line += " " + block[k].strip()
                    k += 1
            where = f"{path.relative_to(ROOT)}:{number}"
            if synopsis:
                words = line[line.index("vtms-ecu ") + len("vtms-ecu ") :].split()
                out.append(Example(where, tuple(words), True))
                continue
            for segment in _segments(shlex.split(line, comments=True)):
                out.append(Example(where, tuple(segment), False))
    return out


def _segments(tokens: list[str]) -> list[list[str]]:
    """The `vtms-ecu` invocations of a shell line, each without the program name."""
    found, current = [], []
    redirect = False
    for token in [*tokens, ";"]:
        if redirect:  # the target of a redirection
            redirect = False
            continue
        if re.fullmatch(r"\d?(>>?|<)(&\d)?", token):
            redirect = not token.endswith(("&1", "&2"))
            continue
        if re.fullmatch(r"\d?(>>?|<)\S+", token):  # 2>/dev/null
            continue
        if token not in SHELL_OPERATORS:
            current.append(token)
            continue
        while current and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*=.*", current[0]):
            current.pop(0)  # environment assignments
        if current[:1] == ["sudo"]:
            current = current[3:] if current[1:2] == ["-u"] else current[1:]
        if current and Path(current[0]).name == "vtms-ecu":
            found.append(current[1:])
        current = []
    return found


EXAMPLES = [e for path in DOC_FILES for e in commands(path)]


@functools.cache
def full_parser() -> argparse.ArgumentParser:
    """The real parser with every subcommand built in full (none chosen on the command line)."""
    saved_argv, saved_chosen = sys.argv, getattr(cli, "_ARGV", None)
    sys.argv = ["vtms-ecu"]
    if hasattr(cli, "_ARGV"):
        cli._ARGV = None  # the arguments of an earlier main() call would choose one
    try:
        return cli.build_parser()
    finally:
        sys.argv = saved_argv
        if hasattr(cli, "_ARGV"):
            cli._ARGV = saved_chosen


def subparser(parser: argparse.ArgumentParser, path: list[str]) -> argparse.ArgumentParser:
    """The parser of the subcommand path (`fleet replay`), following the words that name one."""
    for word in path:
        actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not actions:
            break
        if word in actions[0].choices:  # other words are option values (`--log-level warning`)
            parser = actions[0].choices[word]
    return parser


def option_strings(parser: argparse.ArgumentParser) -> set[str]:
    return {s for a in parser._actions for s in a.option_strings}


def check_options(example: Example) -> None:
    words = list(example.words)
    parser = subparser(full_parser(), [w for w in words if not w.startswith("-")])
    known = option_strings(parser) | option_strings(full_parser())
    named = {m for w in words for m in re.findall(r"(?<![\w-])--?[a-z][a-z0-9-]*", w)}
    unknown = {o for o in named if o not in known}
    assert not unknown, f"{example}: no such option {sorted(unknown)}"


def test_the_docs_hold_command_examples() -> None:
    where = {e.where.split(":")[0] for e in EXAMPLES}
    assert "README.md" in where and len(where) >= 8, sorted(where)
    assert len([e for e in EXAMPLES if not e.synopsis]) >= 30


@pytest.mark.parametrize("example", EXAMPLES, ids=str)
def test_every_example_parses_with_the_real_parser(example: Example) -> None:
    check_options(example)
    if example.synopsis:
        return
    parser = full_parser()
    stderr = io.StringIO()
    try:
        with contextlib.redirect_stderr(stderr), contextlib.redirect_stdout(io.StringIO()):
            args = parser.parse_args(list(example.words))
    except SystemExit as exc:
        assert exc.code == 0 and {"-h", "--help"} & set(example.words), (
            f"{example}: {stderr.getvalue().strip()}"
        )
        return
    assert getattr(args, "run", None) is not None, f"{example}: names no subcommand"


def _cheap(words: tuple[str, ...]) -> tuple[str, ...] | None:
    """The example as it runs in the test (shortened where it would run long), or None."""
    if {"-h", "--help"} & set(words) or words[:2] == ("config", "show"):
        return words
    if words[:1] in (("doctor",), ("simulate",)):
        return words
    if words[:1] == ("demo",):
        extra = ("--speed", "0") if "--speed" not in words else ()
        return (*words, *extra, "--duration", "30", "--plain")
    if words[:1] == ("vehicle",):  # the last --interface wins: the virtual bus, one second
        return (*words, "--interface", "virtual", "--duration", "1")
    return None


RUNNABLE = [(e, w) for e in EXAMPLES if not e.synopsis and (w := _cheap(e.words)) is not None]


def test_the_cheap_kinds_are_all_there() -> None:
    kinds = {w[0] if w[0] != "config" else "config show" for _, w in RUNNABLE}
    assert {"demo", "doctor", "config show", "simulate", "vehicle"} <= kinds, kinds


@pytest.mark.parametrize(("example", "words"), RUNNABLE, ids=[str(e) for e, _ in RUNNABLE])
def test_the_cheap_examples_run(
    example: Example,
    words: tuple[str, ...],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.chdir(tmp_path)
    for name in ("VTMS_CONFIG", "VTMS_INTERFACE", "VTMS_CHANNEL", "NOTIFY_SOCKET"):
        monkeypatch.delenv(name, raising=False)
    try:
        code = cli.main(list(words))
    except SystemExit as exc:  # --help
        code = int(exc.code or 0)
    out = capsys.readouterr()
    missing = [
        words[i + 1]
        for i, w in enumerate(words[:-1])
        if w in INPUT_OPTIONS and not Path(words[i + 1]).exists()
    ]
    missing += [w for w in words if w.endswith(".csv") and not Path(w).exists()]
    if words[0] == "doctor":  # its exit codes say what this machine lacks (no can0 here)
        assert code in (0, *range(2, 9)) and out.out.strip(), (example, code, out)
    elif missing:  # an example file of the reader's (my_car.toml): one clear line, no traceback
        assert code == 2 and out.err.startswith("error: "), (example, out.err)
    else:
        assert code == 0, (example, code, out.err[-2000:])
    if words[0] == "demo":
        assert "demo finished" in out.out
    if words[0] == "simulate" and not missing:
        out_dir = Path(words[words.index("--out") + 1])
        assert (out_dir / "summary.json").is_file() and (out_dir / "plot.png").is_file()


def test_the_readme_is_a_front_door_with_every_command() -> None:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) <= README_MAX_LINES
    assert "    pip install . && vtms-ecu demo\n    pip install '.[test]' && pytest\n" in text
    table = {m.split()[0] for m in re.findall(r"^\| `vtms-ecu (\w[^`]*)`", text, re.MULTILINE)}
    assert table == set(cli.SUBCOMMANDS), set(cli.SUBCOMMANDS) ^ table


@pytest.mark.parametrize("suite", sorted(BENCHMARKS))
def test_each_benchmark_writes_the_figures_the_docs_show(suite: str) -> None:
    results = ROOT / "docs" / "measured" / f"{suite}.md"
    first = results.read_text(encoding="utf-8").splitlines()[0]
    # Written by the suite, or (a run too long for the machine) carried over from an earlier
    # measurement with the command that replaces it.
    written = first.startswith(f"<!-- written by `vtms-ecu bench {suite}")
    carried = first.startswith("<!-- carried over") and f"vtms-ecu bench {suite} " in first
    assert written or carried, first
    pages = "".join(p.read_text(encoding="utf-8") for p in (ROOT / "docs").glob("*.md"))
    assert f'--8<-- "measured/{suite}.md"' in pages, f"no page includes {results.name}"


@pytest.mark.skipif(importlib.util.find_spec("mkdocs") is None, reason="needs the docs extra")
def test_the_site_builds_strict(tmp_path: Path) -> None:
    # --strict: a broken link, a missing anchor or included file, a page left out of the nav fail.
    result = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-f",
         str(ROOT / ".ci" / "mkdocs.yml"), "--site-dir", str(tmp_path / "site")],
        capture_output=True, text=True, cwd=tmp_path, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stdout + result.stderr
    assert (tmp_path / "site" / "calibration" / "index.html").is_file()
