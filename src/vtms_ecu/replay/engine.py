"""Logs -> the service core -> a table with one row per publish tick.

The core is the daemon's own :class:`~vtms_ecu.service.core.ServiceCore`; only the shell differs.
The daemon receives with kernel filters on the input IDs, so replay reads only those IDs from the
log (unrelated traffic is skipped by the log reader before any decoding). Ticks fall on the grid
``origin + k * period_ns``; a frame at exactly a tick time is fed after that tick, as the daemon
does (its loop ticks as soon as the deadline is reached, then receives). The origin is, by
default, the first frame the service itself published in the log (a log recorded from a live run
then replays on the live run's own tick times, so the outputs are identical), else the first
input frame. Input frames
before the origin were sent before the service ran: they are not fed (counted).

A pause of the input frames longer than ``max_gap_s`` (default
:data:`~vtms_ecu.service.core.GAP_LIMIT_S`) is a discontinuity: no ticks run across it; the
core continues as a service started again after it (:meth:`ServiceCore.bridge_gap`: the exact
engine-off cool-down when the engine was reported off before it, else a restart from the
sensor) and the tick grid restarts at the first frame after it. So the ticks, the memory and
the time of a replay are bounded by the frames in the logs (at most ``max_gap_s / dt_s`` ticks
per frame), never by the span of their times. Each one is listed in
``ReplayResult.discontinuities`` with its position.

Result columns: ``time_s`` (from the first tick), every signal of VirtualTemps,
VirtualTempStatus and VirtualTempSigma by DBC name as published (decoded from the output
frames; a sigma's ``NotAvailable`` is NaN), then the latest used value of each input signal by
DBC name (NaN before the first), in DBC units.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from vtms_ecu.canio.dbc import (
    CONTRACT_SIGNALS,
    INPUT_MESSAGES,
    OUTPUT_MESSAGES,
    SIGMA_SIGNALS,
    not_available_value,
)
from vtms_ecu.canio.faults import FaultFlag
from vtms_ecu.errors import DataError
from vtms_ecu.recordings.frames import Frame
from vtms_ecu.recordings.logformats import ReadStats, read_frames
from vtms_ecu.service.core import GAP_LIMIT_S, ServiceCore

__all__ = [
    "RESULT_INPUTS",
    "RESULT_OUTPUTS",
    "Bridged",
    "ReplayResult",
    "replay",
    "replay_frames",
    "tick_origin",
]

RESULT_OUTPUTS: tuple[str, ...] = tuple(s for m in OUTPUT_MESSAGES for s in CONTRACT_SIGNALS[m])
RESULT_INPUTS: tuple[str, ...] = tuple(s for m in INPUT_MESSAGES for s in CONTRACT_SIGNALS[m])
_NS = 1_000_000_000


@dataclass(frozen=True)
class Bridged:
    """One discontinuity of a replay: where, how long, what the core did (``bridge_gap``)."""

    frame_index: int  # input frames fed before it
    at_s: float  # time of the last tick before it, from the first tick [s]
    gap_s: float | None  # the pause of the inputs; None: unknown (the log's clock was reset)
    action: str  # "cool-down" or "restart"

    def describe(self) -> str:
        pause = "a clock reset" if self.gap_s is None else f"a pause of {self.gap_s:.6g} s"
        return (
            f"discontinuity at {self.at_s:.3f} s (after input frame {self.frame_index}): "
            f"{pause}, {self.action}"
        )


@dataclass
class ReplayResult:
    table: pd.DataFrame
    counters: dict[str, int]
    read: ReadStats
    duration_s: float
    ticks: int
    before_origin: int  # input frames older than the first tick, not fed
    timing_s: dict[str, float] = field(default_factory=dict)  # wall time by stage
    #: Frame-clock time of the first row (time_s 0) [ns]: UTC since the epoch for logs that
    #: carry absolute times (candump, BLF, ...), else the log's own time base.
    start_ns: int | None = None
    discontinuities: list[Bridged] = field(default_factory=list)

    @property
    def faults_seen(self) -> FaultFlag:
        flags = self.table["FaultFlags"].to_numpy(np.int64) if len(self.table) else []
        return FaultFlag(int(np.bitwise_or.reduce(flags)) if len(flags) else 0)


def tick_origin(paths: Sequence[str | Path], core: ServiceCore) -> int | None:
    """The time of the first output frame of the service in the logs, or None."""
    ids = {core.db.get_message_by_name(name).frame_id for name in OUTPUT_MESSAGES}
    for frame in read_frames(paths, ids, ReadStats()):
        return frame.t_ns
    return None


def replay(
    paths: Sequence[str | Path],
    core: ServiceCore,
    *,
    origin: int | str = "auto",
    progress: Callable[[float], None] | None = None,
    stats: ReadStats | None = None,
    max_gap_s: float = GAP_LIMIT_S,
) -> ReplayResult:
    """Run the logs through ``core``, ticks from ``origin`` (ns, ``"auto"`` or ``"first-frame"``).

    ``max_gap_s``: the longest pause of the inputs ticked through (see the module docstring);
    the log readers judge leaping timestamps by it too.

    ``"auto"``: :func:`tick_origin` if the service's output frames are in the logs, else the
    first input frame (``"first-frame"``).

    ``progress(log_seconds_done)`` is called about once per 1000 ticks.
    """
    stats = stats if stats is not None else ReadStats()
    if origin == "auto":
        origin_ns = tick_origin(paths, core)
    elif origin == "first-frame":
        origin_ns = None
    elif isinstance(origin, int):
        origin_ns = origin
    else:
        raise ValueError(f"origin: {origin!r} is not 'auto', 'first-frame' or ns")
    frames = read_frames(paths, frozenset(core.receive_ids), stats, max_gap_s)
    return replay_frames(
        frames, core, origin_ns=origin_ns, progress=progress, stats=stats, max_gap_s=max_gap_s
    )


def replay_frames(
    frames: Iterable[Frame],
    core: ServiceCore,
    *,
    origin_ns: int | None = None,
    progress: Callable[[float], None] | None = None,
    stats: ReadStats | None = None,
    max_gap_s: float = GAP_LIMIT_S,
) -> ReplayResult:
    """:func:`replay` for frames in time order (e.g. :func:`~vtms_ecu.recordings.table_frames`
    without a file); ``origin_ns`` None: the first frame. Frames of other IDs are ignored."""
    stats = stats if stats is not None else ReadStats()
    db = core.db
    decoders = {}
    for name in (*INPUT_MESSAGES, *OUTPUT_MESSAGES):
        message = db.get_message_by_name(name)
        decoders[message.frame_id] = (name, message.decode_simple)  # type: ignore[assignment]
    input_ids = frozenset(core.receive_ids)
    out_index = {name: i for i, name in enumerate(RESULT_OUTPUTS)}
    in_index = {name: i for i, name in enumerate(RESULT_INPUTS)}
    latest_used: dict[int, bytes] = {}  # input ID -> payload of its latest used frame
    decoded_inputs = np.full(len(RESULT_INPUTS), np.nan)
    decoded_from: dict[int, bytes] = {}
    rows_t: list[int] = []
    rows_out: list[list[float]] = []
    rows_in: list[np.ndarray] = []
    period = core.period_ns
    on_data = core.on_data
    tick = core.tick
    next_ns = origin_ns
    before_origin = 0
    ticks = 0
    if not (math.isfinite(max_gap_s) and max_gap_s > 0):
        raise ValueError(f"max_gap_s must be a positive number of seconds, got {max_gap_s!r}")
    limit_ns = round(max_gap_s * _NS)
    last_ns = origin_ns  # the latest frame fed (the origin before the first)
    fed = 0
    bridged: list[Bridged] = []
    skipped_ns = 0  # log time across discontinuities, not ticked

    cache: dict[tuple[int, bytes], dict[str, float]] = {}

    def decoded(frame_id: int, payload: bytes) -> dict[str, float]:
        # Key without CRC and counter (byte 0, low nibble of byte 1): a payload repeats often.
        key = (frame_id, bytes((payload[1] & 0xF0,)) + payload[2:])
        values = cache.get(key)
        if values is None:
            if len(cache) > 4096:
                cache.clear()
            values = cache[key] = decoders[frame_id][1](payload, False, True, False, False)
        return values

    def publish(t_ns: int, frames: list) -> None:
        if not frames:
            return
        row = [np.nan] * len(RESULT_OUTPUTS)
        for msg in frames:
            for signal, value in decoded(msg.arbitration_id, bytes(msg.data)).items():
                i = out_index.get(signal)
                if i is not None:
                    row[i] = value
        for frame_id, payload in latest_used.items():
            if decoded_from.get(frame_id) is not payload:
                decoded_from[frame_id] = payload
                for signal, value in decoded(frame_id, payload).items():
                    i = in_index.get(signal)
                    if i is not None:
                        decoded_inputs[i] = value
        rows_t.append(t_ns)
        rows_out.append(row)
        rows_in.append(decoded_inputs.copy())

    t_start = time.perf_counter()
    cpu_start = time.thread_time()
    # Stages are timed in CPU time of this thread: the machine may be shared, and wall time
    # would charge the waits for the processor to whichever stage was running.
    perf = time.thread_time
    t_rx = t_tick = t_pub = 0.0
    for frame in frames:
        if frame.arbitration_id not in input_ids:
            continue  # the daemon's receive filter
        t_ns = frame.t_ns
        if next_ns is None:
            next_ns = origin_ns = last_ns = t_ns
        elif t_ns < origin_ns:  # type: ignore[operator]
            before_origin += 1
            continue
        if t_ns - last_ns > limit_ns:  # type: ignore[operator]
            reset = any(d.gap_s is None and d.at_ns == last_ns for d in stats.discontinuities)
            gap_s = None if reset else (t_ns - last_ns) / _NS  # type: ignore[operator]
            at_s = ((rows_t[-1] if rows_t else origin_ns) - origin_ns) / _NS  # type: ignore[operator]
            bridged.append(Bridged(fed, at_s, gap_s, core.bridge_gap(gap_s)))
            skipped_ns += t_ns - next_ns
            next_ns = t_ns
        while next_ns <= t_ns:  # a tick due at the frame's time runs first, as in the daemon
            t0 = perf()
            out = tick(next_ns)
            t1 = perf()
            publish(next_ns, out)
            t_tick += t1 - t0
            t_pub += perf() - t1
            ticks += 1
            next_ns += period
            if progress is not None and ticks % 1000 == 0:
                progress((next_ns - origin_ns) / _NS)  # type: ignore[operator]
        t0 = perf()
        if on_data(frame.arbitration_id, frame.data, t_ns, frame.is_extended, frame.is_fd):
            latest_used[frame.arbitration_id] = frame.data
        t_rx += perf() - t0
        last_ns = t_ns
        fed += 1
    if next_ns is None:
        raise DataError(f"no input frames ({', '.join(INPUT_MESSAGES)}) to replay")
    out = tick(next_ns)
    publish(next_ns, out)
    ticks += 1
    t_total = time.perf_counter() - t_start
    cpu_total = time.thread_time() - cpu_start
    first = rows_t[0] if rows_t else next_ns
    table = pd.DataFrame(
        np.hstack([np.asarray(rows_out, float), np.asarray(rows_in, float)])
        if rows_t
        else np.empty((0, len(RESULT_OUTPUTS) + len(RESULT_INPUTS))),
        columns=[*RESULT_OUTPUTS, *RESULT_INPUTS],
    )
    table.insert(0, "time_s", (np.asarray(rows_t, np.int64) - first) / _NS)
    for name in (
        "StagnantCoolantTempQual",
        "ValveBridgeTempQual",
        "CoolantTempEngineOutModelQual",
        "OilTempModelQual",
        "ServiceMode",
        "FaultFlags",
    ):
        table[name] = table[name].astype(np.int64)
    sigma_message = db.get_message_by_name("VirtualTempSigma")
    for name in SIGMA_SIGNALS.values():
        na = not_available_value(sigma_message.get_signal_by_name(name))
        table.loc[np.isclose(table[name], na), name] = np.nan
    return ReplayResult(
        table=table,
        counters=core.counters(),
        read=stats,
        duration_s=(next_ns - origin_ns - skipped_ns) / _NS,  # type: ignore[operator]
        ticks=ticks,
        before_origin=before_origin,
        start_ns=rows_t[0] if rows_t else None,
        discontinuities=bridged,
        timing_s={
            "read_s": cpu_total - t_rx - t_tick - t_pub,  # log reading and ID filtering
            "decode_s": t_rx,  # core.on_data: E2E, cantools decoding, SI, supervision
            "model_s": t_tick,  # core.tick: supervision, model step, output encoding
            "results_s": t_pub,  # result rows (decoding the published frames)
            "total_s": t_total,  # wall time
            "cpu_s": cpu_total,  # CPU time of the whole run; the stages above add up to it
        },
    )
