"""`vtms-ecu bench fleet`: scaling of a fleet job over 1, 2 and all workers of this machine.

50 generated one-hour recordings (quick: 6 of 10 minutes) go through the model task on a
LocalCluster of 1, 2 and os.cpu_count() worker processes (one thread each). Figures: wall time,
throughput in recording-hours per wall-clock second, and the efficiency against one worker
(throughput / (workers x throughput of one worker)), the workers' busy fraction (task time /
workers x wall) and their CPU share (process CPU time / workers x wall). Cluster start-up is not
timed; every run writes a fresh results folder. The machine is shared: the load average is
reported with them.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from vtms_ecu.benchmarking import Report
from vtms_ecu.fleet.generate import write_recording
from vtms_ecu.fleet.runner import fleet_client, run_job
from vtms_ecu.fleet.spec import expand_inputs
from vtms_ecu.vehicle import load_vehicle

RECORDINGS, DURATION_S = 50, 3600.0
QUICK_RECORDINGS, QUICK_DURATION_S = 6, 600.0


def run(quick: bool) -> Report:
    from vtms_ecu.cli.fleet import quiet_dask

    quiet_dask()
    count, duration = (QUICK_RECORDINGS, QUICK_DURATION_S) if quick else (RECORDINGS, DURATION_S)
    report = Report("fleet")
    cores = os.cpu_count() or 1
    counts = sorted({1, min(2, cores), cores})
    vehicle = load_vehicle()
    with tempfile.TemporaryDirectory(prefix="vtms-fleet-bench-") as tmp:
        folder = Path(tmp) / "recordings"
        started = time.perf_counter()
        with fleet_client(n_workers=cores) as client:  # the recordings are a fleet job too
            futures = [
                client.submit(
                    write_recording,
                    folder / f"trip_{i:04d}.csv",
                    vehicle,
                    duration,
                    i,
                    -10.0 + 45.0 * i / max(count - 1, 1),
                    pure=False,
                )
                for i in range(count)
            ]
            client.gather(futures)
        report.figures["generation_s"] = time.perf_counter() - started
        specs = expand_inputs([str(folder / "*.csv")])
        hours = count * duration / 3600.0
        report.figures["recordings"] = count
        report.figures["recording_hours"] = hours
        report.figures["cores"] = cores
        throughput: dict[int, float] = {}
        for n in counts:
            with fleet_client(n_workers=n) as client:
                client.wait_for_workers(n)
                t0 = time.perf_counter()
                summary = run_job(client, specs, Path(tmp) / f"out-{n}", "model", rerun=True)
                wall = time.perf_counter() - t0
            failed = int((summary["status"] != "ok").sum())
            # How busy the workers were, and how much of a core they got while busy: on a
            # shared machine the second is what limits the scaling, not the scheduler.
            report.figures[f"busy_fraction_{n}_workers"] = summary["wall_s"].sum() / (n * wall)
            report.figures[f"cpu_share_{n}_workers"] = summary["cpu_s"].sum() / (n * wall)
            throughput[n] = hours / wall
            report.figures[f"wall_s_{n}_workers"] = wall
            report.figures[f"rec_hours_per_s_{n}_workers"] = throughput[n]
            report.figures[f"efficiency_{n}_workers"] = throughput[n] / (n * throughput[1])
            report.check(f"failed_recordings_{n}_workers", failed, "", "==", 0)
        report.figures["load_average_1min_after"] = os.getloadavg()[0]
    return report
