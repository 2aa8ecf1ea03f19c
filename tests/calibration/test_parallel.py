"""Model runs of a calibration in worker processes: the same results as in one process."""

from __future__ import annotations

import dataclasses
import logging
import os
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
