"""Which recordings a job covers: files, globs, manifests, ids and tags."""

from __future__ import annotations

from pathlib import Path

import pytest

from vtms_ecu.errors import ConfigError, DataError
from vtms_ecu.fleet.spec import RecordingSpec, expand_inputs, read_manifest


def _touch(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("time_s\n")
    return path


def test_globs_and_files_each_once_with_suffix_presets(tmp_path: Path) -> None:
    a = _touch(tmp_path / "a.csv")
    _touch(tmp_path / "b.blf")
    specs = expand_inputs([str(tmp_path / "*"), str(a)])
    assert [s.id for s in specs] == ["a", "b"]
    assert [s.preset for s in specs] == ["generic", "can"]
    assert all(Path(s.path).is_absolute() for s in specs)


def test_colliding_stems_get_their_folder(tmp_path: Path) -> None:
    _touch(tmp_path / "summer" / "trip.csv")
    _touch(tmp_path / "winter" / "trip.csv")
    specs = expand_inputs([str(tmp_path / "*" / "trip.csv")])
    assert sorted(s.id for s in specs) == ["summer__trip", "winter__trip"]


def test_unmatched_pattern_and_missing_file_are_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="matches no file"):
        expand_inputs([str(tmp_path / "*.blf")])
    with pytest.raises(ConfigError, match="no such file"):
        expand_inputs([str(tmp_path / "absent.csv")])
    _touch(tmp_path / "x.xyz")
    with pytest.raises(ConfigError, match="no preset"):
        expand_inputs([str(tmp_path / "x.xyz")])


def test_manifest_resolves_relative_paths_presets_and_tags(tmp_path: Path) -> None:
    _touch(tmp_path / "data" / "one.csv")
    _touch(tmp_path / "data" / "two.csv")
    (tmp_path / "car.toml").write_text("")
    manifest = tmp_path / "fleet.csv"
    manifest.write_text(
        "path,vehicle,preset,tags\n"
        "data/one.csv,car.toml,carobd,season=winter;site=north\n"
        "data/two.csv,,,\n"
    )
    one, two = read_manifest(manifest, vehicle=None)
    assert one == RecordingSpec(
        id="one",
        path=str(tmp_path / "data" / "one.csv"),
        preset="carobd",
        vehicle=str(tmp_path / "car.toml"),
        tags=(("season", "winter"), ("site", "north")),
    )
    assert (two.preset, two.vehicle, two.tags) == ("generic", None, ())


def test_manifest_errors_name_the_problem(tmp_path: Path) -> None:
    bad = tmp_path / "m.csv"
    bad.write_text("file,vehicle\nx.csv,\n")
    with pytest.raises(DataError, match="no 'path' column"):
        read_manifest(bad)
    bad.write_text("path,colour\nx.csv,red\n")
    with pytest.raises(DataError, match="unknown column"):
        read_manifest(bad)
    bad.write_text("path,tags\nx.csv,winter\n")
    with pytest.raises(ConfigError, match="line 2: tag 'winter' is not key=value"):
        read_manifest(bad)
    bad.write_text("path,id\na.csv,same\nb.csv,same\n")
    with pytest.raises(ConfigError, match="not unique: same"):
        read_manifest(bad)


def test_fingerprint_follows_the_input_bytes_vehicle_and_task(tmp_path: Path) -> None:
    path = _touch(tmp_path / "r.csv")
    spec = RecordingSpec(id="r", path=str(path), preset="generic")
    first = spec.fingerprint("v1", "model")
    assert spec.fingerprint("v1", "model") == first
    assert spec.fingerprint("v2", "model") != first
    assert spec.fingerprint("v1", "replay") != first
    path.write_text("time_s,engine_speed_rpm\n")
    assert spec.fingerprint("v1", "model") != first
