"""Independent model runs of a calibration spread over the machine's cores.

A calibration spends its time in model runs that do not depend on each other: the columns of
a finite-difference Jacobian, the jittered draws of the validation score, the sizes of the
validation probe. `run_many` evaluates such a batch in worker processes, one per core, and
returns the results in order; each run is a pure function of its arguments, so the results
are the same as in one process, only sooner.

Workers: `VTMS_CALIBRATION_WORKERS` if set (1 runs everything in this process), else the cores this
process may use; this process runs one chunk of each batch itself. A daemonic process (a Dask
worker) and a worker itself run their batches in-process. The pool starts at the first batch
and lives until the interpreter exits or `shutdown`. It uses the spawn start method (no fork
of a process with threads, and the workers are this process's children, so their CPU time
is counted when they end); as with every spawned worker in Python, a script that calibrates
must guard its main code with `if __name__ == "__main__":` (the workers import the script).
If the workers fail, that batch and all later ones run in this process, with a warning.
"""

from __future__ import annotations

import atexit
import itertools
import logging
import multiprocessing
import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

from vtms_ecu.errors import ConfigError

T = TypeVar("T")
R = TypeVar("R")

log = logging.getLogger(__name__)

ENV = "VTMS_CALIBRATION_WORKERS"
_pool: ProcessPoolExecutor | None = None
_pool_size = 0
_in_worker = False
_broken = False  # the workers failed once: in-process from then on


def workers() -> int:
    """Worker processes a batch may use (1: in this process)."""
    if _in_worker or multiprocessing.current_process().daemon:
        return 1
    raw = os.environ.get(ENV, "").strip()
    if raw:
        try:
            n = int(raw)
        except ValueError:
            raise ConfigError(f"{ENV}: expected a whole number of workers, got {raw!r}") from None
        if not 1 <= n <= 256:
            raise ConfigError(f"{ENV}: {n} outside [1, 256]")
        return n
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def _start_worker() -> None:
    global _in_worker
    _in_worker = True
    parent = multiprocessing.parent_process()
    if parent is not None:  # a worker does not outlive a killed parent
        threading.Thread(target=_exit_with, args=(parent,), daemon=True).start()


def _exit_with(parent: multiprocessing.process.BaseProcess) -> None:
    parent.join()
    os._exit(0)


def _run_chunk(fn: Callable[[Any, T], R], shared: Any, items: Sequence[T]) -> list[R]:
    return [fn(shared, item) for item in items]


def _get_pool(n: int) -> ProcessPoolExecutor:
    global _pool, _pool_size
    if _pool is None or _pool_size != n:
        if _pool is not None:
            _pool.shutdown()
        ctx = multiprocessing.get_context("spawn")
        _pool = ProcessPoolExecutor(n, mp_context=ctx, initializer=_start_worker)
        _pool_size = n
    return _pool


@atexit.register
def shutdown() -> None:
    """Stop the worker processes (at exit, or to free them early)."""
    global _pool
    if _pool is not None:
        _pool.shutdown(cancel_futures=True)
        _pool = None


def run_many(fn: Callable[[Any, T], R], shared: Any, items: Sequence[T]) -> list[R]:
    """[fn(shared, item) for item in items], spread over the workers in contiguous chunks.

    `fn` must be a module-level function and `shared` and the items picklable: `shared` (the
    recordings, the setup) travels once per chunk, not once per item.
    """
    global _broken
    n = min(workers(), len(items))
    if n <= 1 or _broken:
        return [fn(shared, item) for item in items]
    # This process takes the first chunk itself, the n - 1 workers the others.
    (a0, b0), *rest = itertools.pairwise(round(i * len(items) / n) for i in range(n + 1))
    pool = _get_pool(workers() - 1)
    futures = [pool.submit(_run_chunk, fn, shared, items[a:b]) for a, b in rest]
    out = _run_chunk(fn, shared, items[a0:b0])
    try:
        for f in futures:
            out.extend(f.result())
    except BrokenProcessPool as exc:
        _broken = True
        shutdown()
        log.warning(
            "calibration worker processes failed (%s); running in this process from here on"
            " (a script that calibrates must guard its main code with"
            " `if __name__ == '__main__':`, or set %s=1)",
            exc,
            ENV,
        )
        return [fn(shared, item) for item in items]
    return out
