"""`vtms-ecu bench calibration`: the whole calibration on three one-hour recordings.

Target: within 5 minutes on the 2-core development machine, the effect loop included. The
recordings are three one-hour trips of the reference plant (`calibration.plant`): always
available and reproducible; two calibrate, one validates.

`VTMS_BENCH_MATRIX=1` also runs the per-effect proof matrix (each library effect in the
plant, absent from the model) and adds one line per effect to the figures; it takes long.
"""

from __future__ import annotations

import os
import resource
import tempfile
import time
from pathlib import Path

from vtms_ecu.benchmarking import Report
from vtms_ecu.calibration import parallel, plant
from vtms_ecu.calibration.pipeline import calibrate_recordings
from vtms_ecu.vehicle import load_vehicle, reference_vehicle_path

HOUR_ROUTES = (
    ("nedc+wltc+stopstart", 10.0),
    ("cruise900+wltc+nedc", 20.0),
    ("stopstart+wltc+nedc", 25.0),
)


def _children_cpu_s() -> float:
    """CPU time of the ended worker processes."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def run(quick: bool) -> Report:
    rep = Report("calibration")
    vehicle = load_vehicle()
    t0 = time.perf_counter()
    recs = [
        plant.run_plant(vehicle, r, a, (), seed=i, name=f"{r}@{a:g}C").recording
        for i, (r, a) in enumerate(HOUR_ROUTES)
    ]
    rep.figures["plant_s"] = time.perf_counter() - t0
    rep.figures["recording_h"] = [round(r.duration_s / 3600, 2) for r in recs]
    parallel.shutdown()  # the pool starts inside the timed part, and ends there
    with tempfile.TemporaryDirectory() as tmp:
        t0, c0, k0 = time.perf_counter(), time.process_time(), _children_cpu_s()
        out = calibrate_recordings(
            recs[:2], recs[2:], reference_vehicle_path(), Path(tmp), quick=quick
        )
        parallel.shutdown()
        wall = time.perf_counter() - t0
        # CPU time of this process and its workers: the figure that does not depend on the
        # other load (wall time falls with the workers, CPU time does not).
        rep.figures["calibration_cpu_s"] = time.process_time() - c0 + _children_cpu_s() - k0
    rep.figures["workers"] = parallel.workers()
    rep.figures["effects_added"] = ",".join(e["name"] for e in out["effects_added"]) or "none"
    rep.figures["candidates_tested"] = len(out["effects_tested"])
    m = out["final"]["metrics"]["validation"]["coolant_engine_out_degC"]
    rep.figures["validation_rmse_K"] = m["rmse_K"]
    rep.figures["load_1min"] = os.getloadavg()[0]
    rep.check("calibration_wall_s", wall, "s", "<=", 300.0)
    if os.environ.get("VTMS_BENCH_MATRIX") == "1":
        from vtms_ecu.calibration.matrix import effect_matrix

        for row in effect_matrix(vehicle):
            rep.figures[f"matrix_{row['effect']}"] = (
                f"first={row['first_added']} rmse {row['baseline_rmse_K']:.2f}->"
                f"{row['final_rmse_K']:.2f} K (no-effect {row['reference_rmse_K']:.2f}) "
                f"{'PASS' if row['passed'] else 'FAIL'}"
            )
    return rep
