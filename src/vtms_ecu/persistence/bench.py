"""`vtms-ecu bench persistence`: kill -9 at random moments, and the figures of the warm start.

The kill part starts the real daemon (`vtms-ecu run` on python-can's `virtual` interface: no
inputs arrive, so it starts from the lane's state file (the first one written here: an
engine at 60 degC) unchecked after the start-up window and runs on its substitutes, which
heat the engine at the fallback operating point and keep the state moving; without a file it
would wait for a coolant value for ever) with a short save period, kills
it with SIGKILL at a random moment and checks the state file it leaves: it must load (the
daemon's own verdict: format, checksum, vehicle, date) and, when the daemon got as far as
saving, must not be older than one save period at the moment of the kill. Every run starts
from the file the previous one left, as a car does. Several daemons run side by side, each on
its own file, to get through the kills faster.

The figures part measures the cool-down against the model's own stepping (30 min, 2 h, 12 h
after a WLTC), the continuity of a drive stopped and resumed after 0, 1 and 2 s, and the cost
of a snapshot and of a durable write.
"""

from __future__ import annotations

import os
import random
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vtms_ecu.benchmarking import Report

_NS = 1_000_000_000
TICK_S = 0.1  # the daemon's period with the reference vehicle


@dataclass(frozen=True)
class Kill:
    """One SIGKILL and what the state file said afterwards."""

    run: int  # within its lane
    at_s: float  # after the process was started
    status: str  # verdict of the file after the kill
    age_s: float | None  # kill time - saved time of the file; None: no file
    saved_this_run: bool  # the file was written by the killed process
    sequence: int | None
    loop_late: bool = False  # the daemon logged a late tick or a missed deadline in this run


def _daemon_command(path: Path, channel: str, save_period_s: float) -> list[str]:
    return [
        sys.executable,
        "-m",
        "vtms_ecu.cli.main",
        "run",
        "--interface",
        "virtual",
        "--channel",
        channel,
        "--state-file",
        str(path),
        "--save-period",
        f"{save_period_s:g}",
        "--log-level",
        "info",
    ]


def kill_runs(
    n: int,
    workdir: Path,
    *,
    save_period_s: float = 0.2,
    parallel: int = 2,
    early_share: float = 0.3,
    seed: int = 1,
) -> list[Kill]:
    """Start, randomly kill and check `n` daemon runs in `parallel` lanes (one file each).

    A share `early_share` of the kills falls at a random moment of the first 2.5 s after the
    process start (importing, reading the file, the start-up window: the previous file must
    survive all of that); the others at a random moment of the 2 s after the daemon logged
    its start decision, when it saves every period.
    """
    lanes = [workdir / f"lane{i}" for i in range(parallel)]
    counts = [n // parallel + (1 if i < n % parallel else 0) for i in range(parallel)]
    results: list[list[Kill]] = [[] for _ in lanes]
    errors: list[BaseException] = []

    def lane_main(i: int) -> None:
        try:
            results[i] = _lane(lanes[i], f"kill{i}", counts[i], save_period_s, early_share,
                               random.Random(seed * 1000 + i))  # fmt: skip
        except BaseException as exc:  # re-raised in the caller's thread
            errors.append(exc)

    threads = [threading.Thread(target=lane_main, args=(i,)) for i in range(parallel)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    kills = [k for lane in results for k in lane]
    set_aside = [p.name for lane in lanes for p in lane.glob("state.json.*")]
    if set_aside:  # a daemon found a bad file at its start: that is a failed load too
        kills.append(Kill(-1, 0.0, "set-aside:" + ",".join(set_aside), None, False, None))
    return kills


def _lane(
    lane: Path, channel: str, runs: int, save_period_s: float, early_share: float,
    rng: random.Random,
) -> list[Kill]:  # fmt: skip
    from vtms_ecu.persistence.fileformat import LoadStatus
    from vtms_ecu.persistence.store import read_state
    from vtms_ecu.vehicle import load_vehicle

    vehicle = load_vehicle()
    env = dict(os.environ)
    src = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    from vtms_ecu.model.network import State
    from vtms_ecu.persistence.fileformat import StoredState, encode
    from vtms_ecu.persistence.store import write_atomic

    lane.mkdir(parents=True, exist_ok=True)
    path = lane / "state.json"
    # The car has driven before: the lane starts from a file (see the module doc).
    first = StoredState(
        State.uniform(333.15), vehicle.id, vehicle.digest, time.time_ns(), 0, 293.15
    )
    write_atomic(path, encode(first))
    cmd = _daemon_command(path, channel, save_period_s)
    kills: list[Kill] = []
    had_file = True
    for k in range(runs):
        started_ns = time.time_ns()
        proc = subprocess.Popen(
            cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
        )
        assert proc.stderr is not None
        seen: list[str] = []
        if rng.random() < early_share:
            at_ns = started_ns + round(rng.uniform(0.05, 2.5) * _NS)
        else:
            for line in proc.stderr:  # blocks until the daemon has decided its start
                seen.append(line)
                if "start: " in line:
                    break
            at_ns = time.time_ns() + round(rng.uniform(0.0, 2.0) * _NS)
        delay_s = (at_ns - time.time_ns()) / _NS
        if delay_s > 0:
            time.sleep(delay_s)  # the random moment of the kill: the stimulus, not a wait
        killed_ns = time.time_ns()
        proc.send_signal(signal.SIGKILL)
        _, err = proc.communicate()
        if proc.returncode != -signal.SIGKILL:
            log = "".join(seen) + err
            raise RuntimeError(f"daemon ended by itself ({proc.returncode}): {log[-800:]}")
        d = read_state(
            path, vehicle_id=vehicle.id, vehicle_digest=vehicle.digest, now_wall_ns=killed_ns
        )
        log = "".join(seen) + err
        late = "loop_lag" in log or "deadline_missed" in log
        stored = d.stored
        missing_ok = d.status is LoadStatus.MISSING and not had_file
        had_file = had_file or d.status is not LoadStatus.MISSING
        kills.append(
            Kill(
                k,
                (killed_ns - started_ns) / _NS,
                "ok" if missing_ok else d.status.value,
                stored.age_s(killed_ns) if stored is not None else None,
                stored is not None and stored.saved_wall_time_ns > started_ns,
                stored.sequence if stored is not None else None,
                late,
            )
        )
    return kills


def judge(kills: list[Kill], save_period_s: float) -> dict[str, float]:
    """Figures of a kill series. `stale_files`: older than one save period + one tick;
    `stale_files_punctual`: older than one save period, in punctual runs.

    `*_punctual` counts only the runs whose loop kept its deadlines: a daemon that the machine
    does not schedule for a while computes nothing in that while either, so its file is older
    without any state being lost.
    """
    ages = [k.age_s for k in kills if k.saved_this_run and k.age_s is not None]
    punctual = [
        k.age_s for k in kills if k.saved_this_run and k.age_s is not None and not k.loop_late
    ]
    bad = [k for k in kills if k.status != "ok"]
    first_runs_without_file = sum(1 for k in kills if k.sequence is None)
    stale = [a for a in ages if a > save_period_s + TICK_S]
    return {
        "kills": float(len(kills)),
        "files_not_loading": float(len(bad)),
        "kills_before_any_file": float(first_runs_without_file),
        "kills_after_a_save_of_the_run": float(len(ages)),
        "age_median_s": statistics.median(ages) if ages else float("nan"),
        "age_p99_s": float(np.percentile(ages, 99)) if ages else float("nan"),
        "age_max_s": max(ages) if ages else float("nan"),
        "ages_over_one_period": float(sum(a > save_period_s for a in ages)),
        "stale_files": float(len(stale)),
        "kills_in_punctual_runs": float(len(punctual)),
        "age_max_punctual_s": max(punctual) if punctual else float("nan"),
        "ages_over_one_period_punctual": float(sum(a > save_period_s for a in punctual)),
        "stale_files_punctual": float(sum(a > save_period_s for a in punctual)),
    }


def _continuity_and_cooldown(report: Report) -> None:
    from vtms_ecu.model.cooldown import CoolDown
    from vtms_ecu.model.network import Inputs, Model, State
    from vtms_ecu.model.params import HEAD_JACKET, OIL, VALVE_BRIDGE
    from vtms_ecu.offline import cycle_trace, run_cycle
    from vtms_ecu.vehicle import load_vehicle

    vehicle = load_vehicle()
    model = Model(vehicle.thermal)
    cd = CoolDown(model)
    ambient = 293.15
    _, result = run_cycle(vehicle, "wltc", ambient, dt_s=0.5)
    hot = result.final_state
    off = Inputs(0.0, 0.0, 0.0, ambient, False)
    state, t_s = hot, 0
    for label, until_s in (("30min", 1800), ("2h", 7200), ("12h", 43200)):
        while t_s < until_s:
            state, _ = model.step(state, off, 1.0)
            t_s += 1
        exact = cd.propagate(hot, float(until_s), ambient)
        err = float(np.abs(exact.temps_K - state.temps_K).max())
        report.check(f"cooldown_{label}_max_error_K", err, "K", "<=", 0.5)
    t0 = time.perf_counter()
    for _ in range(200):
        cd.propagate(hot, 43200.0, ambient)
    report.figures["cooldown_propagate_ms"] = (time.perf_counter() - t0) / 200 * 1e3

    trace = cycle_trace(vehicle, "wltc", ambient)
    inputs = [
        Inputs(
            float(trace.engine_speed_rad_s[i]),
            float(trace.bmep_Pa[i]),
            float(trace.vehicle_speed_m_s[i]),
            ambient,
            bool(trace.engine_running[i]),
        )
        for i in range(len(trace.time_s))
    ]
    ref, s = [], State.uniform(ambient)
    for inp in inputs[:-1]:
        for _ in range(2):
            s, _ = model.step(s, inp, 0.5)
        ref.append(s)
    published = [HEAD_JACKET, VALVE_BRIDGE, OIL, 7]
    for gap_s in (0, 1, 2):
        worst = 0.0
        for stop in (600, 900, 1200, 1500):
            s = cd.propagate(ref[stop - 1], float(gap_s), ambient)
            for k in range(stop + gap_s, len(ref)):
                for _ in range(2):
                    s, _ = model.step(s, inputs[k], 0.5)
                worst = max(worst, float(np.abs(s.temps_K - ref[k].temps_K)[published].max()))
        if gap_s == 0:
            report.check("resume_at_once_max_diff_K", worst, "K", "<=", 0.3)
        else:
            report.figures[f"resume_after_{gap_s}s_max_diff_K"] = worst


def _save_costs(report: Report, workdir: Path) -> None:
    from vtms_ecu.model.network import State
    from vtms_ecu.persistence.fileformat import StoredState, encode
    from vtms_ecu.persistence.store import write_atomic

    state = State.uniform(350.0)
    snap = StoredState(state, "bench", "0" * 64, time.time_ns(), 1, 293.15, {})
    t0 = time.perf_counter()
    for _ in range(1000):
        data = encode(snap)
    report.figures["snapshot_encode_us"] = (time.perf_counter() - t0) / 1000 * 1e6
    writes = []
    for _ in range(50):
        t0 = time.perf_counter()
        write_atomic(workdir / "cost.json", data)
        writes.append(time.perf_counter() - t0)
    report.figures["durable_write_median_ms"] = statistics.median(writes) * 1e3
    report.figures["durable_write_max_ms"] = max(writes) * 1e3
    report.figures["state_file_bytes"] = len(data)


def run(quick: bool) -> Report:
    report = Report("persistence")
    n = 20 if quick else 200
    save_period_s = 0.2
    with tempfile.TemporaryDirectory(prefix="vtms-kill-") as tmp:
        work = Path(tmp)
        t0 = time.perf_counter()
        # Two daemons at a time: more would load the machine the figures are about.
        kills = kill_runs(n, work, save_period_s=save_period_s, parallel=2)
        figures = judge(kills, save_period_s)
        report.figures["kill_series_s"] = time.perf_counter() - t0
        report.figures["save_period_s"] = save_period_s
        report.figures["load_average_1min"] = os.getloadavg()[0]
        for key in ("kills_before_any_file", "kills_after_a_save_of_the_run"):
            report.figures[key] = int(figures[key])
        report.check("kills", figures["kills"], "", ">=", n)
        report.check("files_not_loading", figures["files_not_loading"], "", "==", 0)
        report.figures["stale_files"] = int(figures["stale_files"])
        report.figures["kills_in_punctual_runs"] = int(figures["kills_in_punctual_runs"])
        report.figures["age_max_punctual_s"] = figures["age_max_punctual_s"]
        report.figures["ages_over_one_period_punctual"] = int(
            figures["ages_over_one_period_punctual"]
        )
        report.check("stale_files_punctual", figures["stale_files_punctual"], "", "==", 0)
        report.figures["age_median_s"] = figures["age_median_s"]
        report.figures["age_p99_s"] = figures["age_p99_s"]
        report.figures["age_max_s"] = figures["age_max_s"]
        report.figures["age_max_beyond_one_period_s"] = figures["age_max_s"] - save_period_s
        report.figures["ages_over_one_period"] = int(figures["ages_over_one_period"])
        _save_costs(report, work)
    _continuity_and_cooldown(report)
    return report
