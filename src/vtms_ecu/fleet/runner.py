"""Running a fleet job on Dask distributed: one task per recording, results on shared storage.

The worker that processes a recording writes its partition itself (the data never travels through
the scheduler) and returns only the small summary. A recording that cannot be read fails its own
task: `run_recording` turns the exception into a summary row with the reason, so that the job goes
on. A worker that dies (killed, out of memory) is Dask's business: the scheduler hands its tasks to
another worker, up to `distributed.scheduler.allowed-failures` times (default 3), after which that
recording is reported failed with the reason. A recording whose partition is complete for the same
inputs (see `store.py`) is not submitted again.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from vtms_ecu.fleet import store
from vtms_ecu.fleet.spec import RecordingSpec
from vtms_ecu.fleet.tasks import cached_vehicle, resolve_task

if TYPE_CHECKING:
    import pandas as pd
    from distributed import Client

log = logging.getLogger(__name__)

Progress = Callable[[int, int, dict[str, object]], None]


@contextlib.contextmanager
def fleet_client(
    scheduler: str | None = None,
    n_workers: int | None = None,
    processes: bool = True,
    memory_limit: str | float = "auto",
) -> Iterator[Client]:
    """A client of an existing scheduler, or of a LocalCluster on 127.0.0.1 (all cores).

    One thread per worker: the model's time loop holds the GIL, so processes are what scale.
    A worker-saturation of 1 gives each worker one recording at a time (no prefetch): a task
    of minutes gains nothing from queueing on a worker, and a worker that dies then takes
    only its own recording down with it (Dask counts every task on a dead worker as suspect).
    """
    import dask
    from distributed import Client, LocalCluster

    if scheduler:
        with Client(scheduler, timeout="10s") as client:
            yield client
        return
    with (
        dask.config.set({"distributed.scheduler.worker-saturation": 1.0}),
        LocalCluster(
            n_workers=n_workers or os.cpu_count() or 1,
            threads_per_worker=1,
            processes=processes,
            protocol="tcp://",  # also in-process: the same sockets as a real cluster
            host="127.0.0.1",
            scheduler_port=0,
            dashboard_address="127.0.0.1:0",  # its HTTP routes on a free local port
            memory_limit=memory_limit,
        ) as cluster,
        Client(cluster) as client,
    ):
        yield client


def file_digest(path: str | None) -> str:
    """sha256 of a vehicle file's bytes (the packaged reference vehicle for None)."""
    from vtms_ecu.vehicle import reference_vehicle_path

    p = Path(path) if path else reference_vehicle_path()
    try:
        return hashlib.sha256(p.read_bytes()).hexdigest()
    except OSError:
        return "unreadable"


def run_recording(spec: RecordingSpec, out: str, task: str, fingerprint: str) -> dict[str, object]:
    """Process one recording and store its partition; never raises for a bad recording."""
    started, cpu = time.perf_counter(), time.process_time()
    row: dict[str, object] = _identity(spec)
    try:
        ticks, summary = resolve_task(task)(spec)
        vehicle_id = cached_vehicle(spec.vehicle).id
        row.update(vehicle=vehicle_id, status="ok", reason="", **summary)
        ticks = ticks.copy()
        ticks["vehicle"] = vehicle_id
        row["wall_s"] = time.perf_counter() - started
        row["cpu_s"] = time.process_time() - cpu  # the worker's process: one thread each
        row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
        store.write_partition(out, spec.id, ticks, fingerprint, row)
    except Exception as exc:  # every failure of one recording stays with that recording
        log.warning("recording %s failed: %s: %s", spec.id, type(exc).__name__, exc)
        store.remove_partition(out, spec.id)
        reason = f"{type(exc).__name__}: {exc}"
        if os.path.basename(spec.path) not in reason:
            reason += f" ({spec.path})"  # the reason alone names the recording
        row.update(status="failed", reason=reason)
        row["wall_s"] = time.perf_counter() - started
        row["worker"] = f"{socket.gethostname()}:{os.getpid()}"
    return row


def run_job(
    client: Client,
    specs: list[RecordingSpec],
    out: str | Path,
    task: str = "replay",
    rerun: bool = False,
    progress: Progress | None = None,
) -> pd.DataFrame:
    """All recordings through `task` on the cluster; returns (and writes) the summary table."""
    from distributed import as_completed

    out = os.path.abspath(out)
    rows: list[dict[str, object]] = []
    futures: dict[Any, tuple[RecordingSpec, str]] = {}
    digests: dict[str | None, str] = {}
    pending = []
    for spec in specs:
        if spec.vehicle not in digests:
            digests[spec.vehicle] = file_digest(spec.vehicle)
        fp = spec.fingerprint(digests[spec.vehicle], task)
        stored = None if rerun else store.completed(out, spec.id, fp)
        if stored is not None:
            rows.append({**stored, "reused": True})
        else:
            pending.append((spec, fp))
    log.info("fleet job: %d recordings, %d already complete", len(specs), len(rows))
    # Largest files first: the long recordings do not end up alone at the tail of the job.
    pending.sort(key=lambda item: -_size(item[0].path))
    for rank, (spec, fp) in enumerate(pending):
        fut = client.submit(
            run_recording,
            spec,
            out,
            task,
            fp,
            key=f"fleet-{spec.id}-{fp[:12]}",
            pure=False,
            priority=len(pending) - rank,
        )
        futures[fut] = (spec, fp)
    done = len(rows)
    for fut in as_completed(list(futures)):
        spec, fp = futures[fut]
        try:
            row = fut.result()
        except Exception as exc:  # e.g. KilledWorker after allowed-failures
            # The result lives on shared storage: a summary lost with a dead worker's memory
            # after its partition was complete is read back from the marker.
            stored = store.completed(out, spec.id, fp)
            row = stored or {
                **_identity(spec),
                "status": "failed",
                "reason": f"{type(exc).__name__}: {exc}",
            }
        row["reused"] = False
        rows.append(row)
        done += 1
        if progress is not None:
            progress(done, len(specs), row)
        fut.release()
    summary = summary_frame(rows, [s.id for s in specs])
    store.write_summary(out, summary)
    return summary


def summary_frame(rows: list[dict[str, object]], order: list[str]) -> pd.DataFrame:
    """Rows in the job's order; tags spread into `tag.<key>` columns."""
    import pandas as pd

    frame = pd.DataFrame(rows)
    if frame.empty:
        return frame
    rank = {rid: i for i, rid in enumerate(order)}
    frame = frame.sort_values("recording", key=lambda s: s.map(rank)).reset_index(drop=True)
    for i, tags in enumerate(frame.get("tags", pd.Series([""] * len(frame)))):
        for item in filter(None, str(tags).split(";")):
            key, _, value = item.partition("=")
            frame.loc[i, f"tag.{key}"] = value
    return frame


def _identity(spec: RecordingSpec) -> dict[str, object]:
    return {
        "recording": spec.id,
        "path": spec.path,
        "preset": spec.preset,
        "vehicle": Path(spec.vehicle).stem if spec.vehicle else "",
        "tags": ";".join(f"{k}={v}" for k, v in spec.tags),
    }


def _size(path: str) -> int:
    try:
        return os.path.getsize(path)
    except OSError:
        return 0
