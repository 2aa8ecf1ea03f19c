"""Worker processes that die mid-job: Dask reschedules their tasks, no result is lost."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import dask
import pandas as pd
import pytest

from vtms_ecu.fleet import store
from vtms_ecu.fleet.runner import fleet_client, run_job
from vtms_ecu.fleet.spec import expand_inputs
from vtms_ecu.fleet.tasks import model_task


@pytest.mark.slow
def test_a_killed_worker_loses_no_results(tmp_path: Path, recordings: list[Path]) -> None:
    chaos = tmp_path / "chaos"
    chaos.mkdir()
    specs = expand_inputs([str(p) for p in recordings])
    modes = {specs[1].id: "once", specs[3].id: "always"}
    specs = [
        dataclasses.replace(s, tags=(("chaos", modes[s.id]), ("chaos_dir", str(chaos))))
        if s.id in modes
        else s
        for s in specs
    ]
    out = tmp_path / "out"
    # One retry after a worker death (Dask's default is 3): the hopeless task gives up sooner.
    with (
        dask.config.set({"distributed.scheduler.allowed-failures": 1}),
        fleet_client(n_workers=2, processes=True, memory_limit="1GiB") as client,
    ):
        summary = run_job(client, specs, out, task="fleet_chaos:kill_worker")
    summary = summary.set_index("recording")
    once, always = specs[1].id, specs[3].id
    assert (chaos / f"{once}.attempts").read_text() == "2"  # killed once, then done elsewhere
    assert summary.loc[once, "status"] == "ok"
    assert summary.loc[always, "status"] == "failed"
    assert "KilledWorker" in summary.loc[always, "reason"]
    ticks = store.read_ticks(out)
    for spec in specs:
        if spec.id == always:
            continue
        alone, _ = model_task(spec)
        stored = ticks[ticks["recording"] == spec.id].drop(columns=["recording", "vehicle"])
        pd.testing.assert_frame_equal(stored.reset_index(drop=True), alone, check_exact=True)
