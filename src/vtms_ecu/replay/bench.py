"""`vtms-ecu bench replay`: a one-hour log through the replay, in .blf and candump .log.

The log holds the input messages at their DBC cycle times (EngineData 50/s, VehicleData and
CoolantData 10/s) and 1000 frames/s of unrelated traffic on five other IDs: 3.85 million frames.
The files are written once with python-can's writers and kept in the temporary directory
(``vtms_ecu_bench_replay``) for later runs. Figures: frames per second and real-time factor of
the whole replay, and its split between reading (with the ID filter), decoding (E2E, cantools,
supervision of each input frame) and the model (tick: supervision, model step, outputs).

The machine is shared: the real-time factor is checked on the CPU time of the replay
(``*_cpu_s``; the stages ``*_read_s`` .. ``*_results_s`` are CPU times that add up to it), which
other load inflates far less than wall time; the wall time (``*_total_s``) and the load average
at the start are given beside it.
"""

from __future__ import annotations

import os
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pandas as pd

from vtms_ecu.benchmarking import Report
from vtms_ecu.canio.dbc import load_database
from vtms_ecu.recordings import Frame, read_frames, table_frames, write_log
from vtms_ecu.vehicle import load_vehicle

from .engine import replay

NOISE_HZ = 1000
NOISE_IDS = (0x080, 0x1A0, 0x2F0, 0x350, 0x7DF)
TARGET_RTF_BLF = 200.0
_NS = 1_000_000_000


def _table(duration_s: float) -> pd.DataFrame:
    t = np.arange(0, duration_s + 1, 1.0)
    return pd.DataFrame(
        {
            "time_s": t,
            "engine_speed_rpm": 1800 + 900 * np.sin(t / 37),
            "bmep_bar": 6 + 5 * np.sin(t / 23),
            "vehicle_speed_kmh": 70 + 40 * np.sin(t / 91),
            "ambient_temp_degC": 20.0,
            "coolant_engine_out_degC": np.minimum(20 + t / 8, 90),
        }
    )


def _traffic(duration_s: float) -> Iterator[Frame]:
    """Input frames merged in time order with evenly spaced unrelated frames (streamed)."""
    inputs = table_frames(_table(duration_s), load_database())
    rng = np.random.default_rng(7)
    step_ns = _NS // NOISE_HZ
    n_noise = int(duration_s * NOISE_HZ)
    i = 0
    for start in range(0, n_noise, 100_000):
        k = np.arange(start, min(start + 100_000, n_noise))
        ids = np.asarray(NOISE_IDS)[k % len(NOISE_IDS)].tolist()
        payloads = rng.integers(0, 256, (len(k), 8), dtype=np.uint8)
        for j, t in enumerate((k * step_ns + 500_000).tolist()):
            while i < len(inputs) and inputs[i].t_ns <= t:
                yield inputs[i]
                i += 1
            yield Frame(t, ids[j], payloads[j].tobytes())
    yield from inputs[i:]


def _log(suffix: str, duration_s: float) -> tuple[Path, int]:
    folder = Path(tempfile.gettempdir()) / "vtms_ecu_bench_replay"
    folder.mkdir(exist_ok=True)
    path = folder / f"hour_{int(duration_s)}s_v1{suffix}"
    count = folder / f"{path.name}.count"
    if not (path.exists() and count.exists()):
        n = write_log(path, _traffic(duration_s))
        count.write_text(str(n))
    return path, int(count.read_text())


def run(quick: bool) -> Report:
    from vtms_ecu.service.core import ServiceCore

    duration_s = 300.0 if quick else 3600.0
    db = load_database()
    vehicle = load_vehicle()
    report = Report("replay")
    report.figures["log_duration_s"] = duration_s
    report.figures["unrelated_frames_per_s"] = NOISE_HZ
    report.figures["load_average_1min"] = round(os.getloadavg()[0], 2)
    for suffix in (".blf", ".log"):
        name = suffix.lstrip(".")
        path, n_frames = _log(suffix, duration_s)
        core = ServiceCore(db, vehicle)
        t0 = time.thread_time()
        n_inputs = sum(1 for _ in read_frames([path], core.receive_ids))
        read_only_s = time.thread_time() - t0
        result = replay([path], core, origin="first-frame")
        timing = result.timing_s
        total = timing["total_s"]
        report.figures[f"{name}_frames_in_file"] = n_frames
        report.figures[f"{name}_input_frames"] = n_inputs
        report.figures[f"{name}_file_MB"] = round(path.stat().st_size / 1e6, 1)
        report.figures[f"{name}_read_only_s"] = round(read_only_s, 3)
        report.figures[f"{name}_read_frames_per_s"] = round(n_frames / read_only_s)
        for stage in ("read_s", "decode_s", "model_s", "results_s", "total_s", "cpu_s"):
            report.figures[f"{name}_{stage}"] = round(timing[stage], 3)
        cpu = timing["cpu_s"]
        report.figures[f"{name}_frames_per_s_cpu"] = round(n_frames / cpu)
        report.figures[f"{name}_real_time_factor_wall"] = round(duration_s / total, 1)
        report.figures[f"{name}_model_us_per_tick"] = round(
            timing["model_s"] / result.ticks * 1e6, 1
        )
        rtf = duration_s / cpu
        if suffix == ".blf":
            report.check("blf_real_time_factor_cpu", rtf, "x", ">=", TARGET_RTF_BLF)
        else:
            report.figures["log_real_time_factor_cpu"] = round(rtf, 1)
    return report
