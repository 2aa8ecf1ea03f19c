"""The command's conventions: lazy help, the version, python -m, completion, the log."""

from __future__ import annotations

import importlib.metadata
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from vtms_ecu.cli.main import ALL, SUBCOMMANDS, build_parser

REPO = Path(__file__).resolve().parents[2]
HEAVY = ("pandas", "scipy", "matplotlib", "pyarrow", "distributed", "asammdf", "tqdm")
# Runs main([*command, "--help"]) for each command in one interpreter, as the console script
# would, and reports the top-level modules each of them imported first.
IMPORTS = """
import json, sys
from vtms_ecu.cli.main import main
seen, first = set(sys.modules), {}
for argv in json.loads(sys.argv[1]):
    try:
        main(argv)
    except SystemExit:
        pass
    new = {m.partition(".")[0] for m in sys.modules} - seen
    first[" ".join(argv)] = sorted(new)
    seen |= new
print(json.dumps(first), file=sys.stderr)
"""


def run(*args: str, env: dict[str, str] | None = None, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, *args], capture_output=True, text=True, env=env, cwd=REPO, **kw
    )


def test_help_imports_no_offline_library() -> None:
    # The offline extra is installed here (the test extra brings it), so an import would show.
    argvs = [["--help"], *([name, "--help"] for name in SUBCOMMANDS)]
    out = run("-c", IMPORTS, json.dumps(argvs))
    first = json.loads(out.stderr.strip().splitlines()[-1])
    assert len(first) == len(argvs)
    heavy = {argv: sorted(set(mods) & set(HEAVY)) for argv, mods in first.items()}
    assert all(not mods for mods in heavy.values()), heavy


def test_top_level_help_lists_every_command_with_its_module_summary(capsys) -> None:
    full = build_parser(ALL)
    sub = next(a for a in full._actions if a.dest == "command")
    helps = {c.dest: c.help for c in sub._choices_actions}
    assert helps == {name: entry.summary for name, entry in SUBCOMMANDS.items()}
    with pytest.raises(SystemExit):
        build_parser(None).parse_args(["--help"])
    out = capsys.readouterr().out
    for name, entry in SUBCOMMANDS.items():
        assert name in out and entry.summary[:30] in out


def test_version_is_the_package_metadata_and_python_m_works() -> None:
    expected = importlib.metadata.version("vtms-ecu")
    for args in (
        ["-m", "vtms_ecu", "--version"],
        ["-c", "import vtms_ecu; print(vtms_ecu.__version__)"],
    ):
        out = run(*args)
        assert out.returncode == 0, out.stderr
        assert out.stdout.split()[-1] == expected
    source = (REPO / "src" / "vtms_ecu" / "__init__.py").read_text()
    assert expected not in source  # pyproject.toml is the only place the version is written
    assert (REPO / "src" / "vtms_ecu" / "py.typed").is_file()


@pytest.mark.parametrize("shell", ["bash", "zsh"])
def test_completion_script_knows_the_commands_and_parses(shell, tmp_path) -> None:
    out = run("-m", "vtms_ecu", "completion", shell)
    assert out.returncode == 0, out.stderr
    script = out.stdout
    for name in ("monitor", "replay", "calibrate", "--to-bus", "--interface", "--log-level"):
        assert name in script
    exe = shutil.which(shell)
    if exe is None:
        pytest.skip(f"{shell} is not installed to check the syntax")
    path = tmp_path / f"vtms-ecu.{shell}"
    path.write_text(script)
    check = subprocess.run([exe, "-n", str(path)], capture_output=True, text=True)
    assert check.returncode == 0, check.stderr


def test_a_missing_extra_is_one_line_and_exit_2(tmp_path) -> None:
    # A module of an extra hidden from this interpreter as if it were not installed.
    code = (
        "import sys; sys.modules['distributed'] = None\n"
        "from vtms_ecu.cli.main import main\n"
        f"sys.exit(main(['fleet', 'replay', '{tmp_path}/x.csv', '--out', '{tmp_path}/o']))\n"
    )
    out = run("-c", code)
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        "error: vtms-ecu fleet needs distributed, which is not installed: "
        "pip install 'vtms-ecu[fleet]'"
    ]


# --- logging ----------------------------------------------------------------------------------


def daemon_log(tmp_path, *argv: str, env_extra: dict[str, str] | None = None) -> str:
    """stderr of a short `vtms-ecu ... run` on the virtual bus, written to a file."""
    err = tmp_path / "stderr.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("VTMS_", "JOURNAL_"))}
    env.update(env_extra or {})
    with open(err, "w") as f:
        if env_extra and env_extra.get("JOURNAL_STREAM") == "match":
            st = os.fstat(f.fileno())
            env["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"
        code = subprocess.run(
            [sys.executable, "-m", "vtms_ecu", *argv], stderr=f, stdout=subprocess.DEVNULL, env=env
        ).returncode
    assert code == 0, err.read_text()
    return err.read_text()


RUN = ["run", "--interface", "virtual", "--channel", "vtms-logtest", "--duration", "0.3"]


def test_global_log_level_reaches_run_and_every_command(tmp_path) -> None:
    text = daemon_log(tmp_path, "--log-level", "debug", *RUN)
    assert " DEBUG " in text  # was reset to info by run
    demo = daemon_log(tmp_path, "--log-level", "warning", "demo", "--speed", "0", "--duration", "5")
    assert " INFO " not in demo


def test_under_journald_each_line_carries_its_priority(tmp_path) -> None:
    # JOURNAL_STREAM names stderr's device and inode, as systemd sets it for a service whose
    # output goes to the journal: sd-daemon(3) priority prefixes, no time stamp of our own.
    text = daemon_log(tmp_path, *RUN, env_extra={"JOURNAL_STREAM": "match"})
    lines = text.strip().splitlines()
    assert lines and all(line.startswith(("<6>", "<4>", "<3>", "<7>")) for line in lines), text
    assert any(line.startswith("<6>vtms_ecu.service.daemon: ready ") for line in lines)
    assert any(line.startswith("<6>vtms_ecu.service.daemon: stopped mode=") for line in lines)
    # A stale JOURNAL_STREAM (stderr redirected elsewhere by a wrapper): plain lines.
    text = daemon_log(tmp_path, *RUN, env_extra={"JOURNAL_STREAM": "1:2"})
    assert not text.startswith("<") and " INFO vtms_ecu.service.daemon: ready " in text


def test_journal_priorities_of_warnings_and_errors() -> None:
    import logging

    from vtms_ecu.cli.logsetup import JournalPrefixFormatter

    fmt = JournalPrefixFormatter()

    def line(level: int, msg: str) -> str:
        return fmt.format(logging.LogRecord("vtms_ecu.x", level, __file__, 1, msg, None, None))

    assert line(logging.WARNING, "frame_rejected message=EngineData status=wrong_crc") == (
        "<4>vtms_ecu.x: frame_rejected message=EngineData status=wrong_crc"
    )
    assert line(logging.ERROR, "a\nb") == "<3>vtms_ecu.x: a\n<3>b"  # each journal line
    assert line(logging.CRITICAL, "c").startswith("<2>")
    assert line(logging.DEBUG, "d").startswith("<7>")


def test_python_systemd_handler_is_used_when_installed(tmp_path) -> None:
    journal = pytest.importorskip("systemd.journal")
    from vtms_ecu.cli.logsetup import configure_logging

    err = tmp_path / "err"
    with open(err, "w") as f:
        st = os.fstat(f.fileno())
        os.environ["JOURNAL_STREAM"] = f"{st.st_dev}:{st.st_ino}"
        try:
            import logging

            root = logging.getLogger()
            saved = root.handlers[:]
            root.handlers.clear()
            handler = configure_logging("info", f)
            assert isinstance(handler, journal.JournalHandler)
        finally:
            del os.environ["JOURNAL_STREAM"]
            root.handlers[:] = saved
