"""`vtms-ecu config show` and the example configuration in deploy/."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from vtms_ecu.cli.main import main
from vtms_ecu.config import FIELDS, load_config

EXAMPLE = Path(__file__).resolve().parents[2] / "deploy" / "vtms-ecu.toml"


@pytest.fixture(autouse=True)
def _no_vtms_environment(monkeypatch) -> None:
    for name in FIELDS:
        monkeypatch.delenv(f"VTMS_{name.upper()}", raising=False)


def rows(text: str) -> dict[str, tuple[str, str]]:
    """Table lines -> option: (value, source); the value may contain spaces."""
    out = {}
    for line in text.splitlines()[1:]:
        option, rest = line.split(None, 1)
        value, source = rest.rsplit(None, 1)
        out[option] = (value.strip(), source)
    return out


def test_example_config_loads_and_explains_every_option() -> None:
    config = load_config(EXAMPLE, env={})
    text = EXAMPLE.read_text()
    for name in FIELDS:
        # Each option appears as an assignment (active or commented out) after a comment.
        match = re.search(rf"^(# )?{name} = .*$", text, flags=re.M)
        assert match, f"{name} is not in {EXAMPLE.name}"
        before = text[: match.start()].rstrip().splitlines()[-1]
        assert before.startswith("#"), f"{name} has no explanation above it"
    assert config.sources["channel"] == f"file:{EXAMPLE}"


def test_table_shows_value_and_source_of_every_option(capsys) -> None:
    assert main(["config", "show", "--config", str(EXAMPLE)]) == 0
    shown = rows(capsys.readouterr().out)
    assert list(shown) == list(FIELDS)
    assert shown["channel"] == ("can0", f"file:{EXAMPLE}")
    assert shown["dbc"] == ("none (the packaged contract DBC)", "default")
    assert shown["metrics"] == ("false", f"file:{EXAMPLE}")


def test_environment_outranks_the_file_and_set_outranks_both(capsys, monkeypatch) -> None:
    monkeypatch.setenv("VTMS_CHANNEL", "can1")
    monkeypatch.setenv("VTMS_METRICS", "1")
    args = ["config", "show", "--config", str(EXAMPLE), "--set", "metrics=false"]
    assert main([*args, "--set", "metrics_port=9200"]) == 0
    shown = rows(capsys.readouterr().out)
    assert shown["channel"] == ("can1", "env:VTMS_CHANNEL")
    assert shown["metrics"] == ("false", "cli")
    assert shown["metrics_port"] == ("9200", "cli")
    assert shown["interface"] == ("socketcan", f"file:{EXAMPLE}")


def test_json_output(capsys) -> None:
    assert main(["config", "show", "--json", "--set", "state_file=/var/lib/x/s.json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["state_file"] == {"value": "/var/lib/x/s.json", "source": "cli"}
    assert data["bitrate"] == {"value": 500000, "source": "default"}


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--set", "chanel=can0"], "unknown field"),
        (["--set", "channel"], "expected FIELD=VALUE"),
        (["--set", "bitrate=fast"], "bitrate (cli): expected an integer"),
    ],
)
def test_bad_command_line_values_give_one_error_line(capsys, args, message) -> None:
    assert main(["config", "show", *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith("error: ")
    assert message in err[0]


def test_bad_file_value_names_field_and_file(capsys, tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('channel = "can0"\nmetrics_port = 70000\n')
    assert main(["config", "show", "--config", str(bad)]) == 2
    assert f"metrics_port (file:{bad}): 70000 outside [1, 65535]" in capsys.readouterr().err
