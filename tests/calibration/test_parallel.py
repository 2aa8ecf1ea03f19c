"""Model runs of a calibration in worker processes: the same results as in one process."""

from __future__ import annotations

import dataclasses
import logging
import os
import subprocess
import sys
import time
from collections.abc import Iterator

import numpy as np
import pytest

from vtms_ecu.calibration import fit as ft
from vtms_ecu.calibration import parallel, plant
from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration.loop import validation_probe
from vtms_ecu.errors import ConfigError
from vtms_ecu.vehicle import load_vehicle


def _square(shared: int, item: int) -> int:
    return shared * item * item


def _dies_in_a_worker(shared: int, item: int) -> int:
    if parallel._in_worker:
        os._exit(3)  # a worker that dies (killed, out of memory) breaks the pool
    return shared + item


@pytest.fixture
def two_workers(monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    monkeypatch.setenv(parallel.ENV, "2")
    yield
    parallel.shutdown()


@pytest.fixture(scope="module")
def short_plant() -> tuple[ft.Setup, list, list]:
    vehicle = load_vehicle()
    setup = ft.Setup(
        base=dataclasses.replace(vehicle.thermal, effects=()),
        solid_cp=plant.vehicle_solid_cp(vehicle),
    )
    cal, val = plant.plant_datasets(vehicle, (), 0, (("nedc", 15.0),), (("stopstart", 25.0),))
    return setup, cal, val


def test_results_come_back_in_order_from_every_chunk(two_workers: None) -> None:
    items = list(range(11))  # uneven: chunks of 6 and 5
    assert parallel.workers() == 2
    assert parallel.run_many(_square, 3, items) == [3 * i * i for i in items]


def test_a_fit_is_the_same_with_workers_as_in_one_process(
    short_plant: tuple[ft.Setup, list, list], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each run is a pure function of its arguments: the optimiser sees the same Jacobians,
    so the fitted values agree to the last bit (any difference would mean a run depends on
    the process it ran in)."""
    setup, cal, _ = short_plant
    names = ft.stage_names("warmup")
    fits = {}
    for n in ("1", "2"):
        monkeypatch.setenv(parallel.ENV, n)
        fits[n] = ft.fit(setup, cal, "warmup", names, cp.defaults(), max_nfev=4)
        parallel.shutdown()
    assert fits["1"].evaluations == fits["2"].evaluations > len(names)
    assert fits["1"].values == fits["2"].values
    assert np.array_equal(fits["1"].jac, fits["2"].jac)


def test_the_probe_is_the_same_with_workers(
    short_plant: tuple[ft.Setup, list, list], monkeypatch: pytest.MonkeyPatch
) -> None:
    setup, _, val = short_plant
    start = ft.Candidate(cp.defaults())
    names = ["cabin_heater", "sensor_lag"]
    out = {}
    for n in ("1", "2"):
        monkeypatch.setenv(parallel.ENV, n)
        out[n] = validation_probe(setup, start, names, val, "coolant_engine_out_degC")
        parallel.shutdown()
    assert out["1"] == out["2"]
    assert all(np.isfinite(v) for v in out["1"].values())


def test_a_broken_pool_falls_back_to_this_process(
    two_workers: None, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    monkeypatch.setattr(parallel, "_broken", False)
    with caplog.at_level(logging.WARNING, logger=parallel.__name__):
        got = parallel.run_many(_dies_in_a_worker, 10, [1, 2, 3, 4])
    assert got == [11, 12, 13, 14]
    assert "running in this process" in caplog.text
    assert parallel._broken  # and stays in-process: no new pool per batch
    assert parallel.run_many(_dies_in_a_worker, 0, [5, 6]) == [5, 6]


@pytest.mark.parametrize("raw", ["two", "0", "-1", "1e3"])
def test_a_bad_worker_count_is_a_config_error(monkeypatch: pytest.MonkeyPatch, raw: str) -> None:
    monkeypatch.setenv(parallel.ENV, raw)
    with pytest.raises(ConfigError, match=parallel.ENV):
        parallel.workers()


_ORPHAN_SCRIPT = """
import os, sys, time
from vtms_ecu.calibration import parallel

def pid(shared, item):
    return os.getpid()

if __name__ == "__main__":
    print(parallel.run_many(pid, None, [0, 1])[1], flush=True)
    time.sleep(120)
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads process states from /proc")
def test_a_worker_does_not_outlive_its_killed_parent(tmp_path) -> None:
    """A calibration killed from outside (SIGKILL: no atexit, no pool shutdown) must not
    leave its worker processes behind."""
    script = tmp_path / "calibrating.py"
    script.write_text(_ORPHAN_SCRIPT)
    env = {**os.environ, parallel.ENV: "2"}
    parent = subprocess.Popen(
        [sys.executable, str(script)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        worker = int(parent.stdout.readline())
        assert worker != parent.pid and _alive(worker)
    finally:
        parent.kill()
        parent.wait()
        parent.stdout.close()
    deadline = time.monotonic() + 30.0  # the worker's watch thread ends it at once
    while _alive(worker) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(worker)
