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

Result columns: ``time_s`` (from the first tick), every signal of VirtualTemps and
VirtualTempStatus by DBC name as published (decoded from the output frames), then the latest
used value of each input signal by DBC name (NaN before the first), in DBC units.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from vtms_ecu.canio.dbc import CONTRACT_SIGNALS, INPUT_MESSAGES, OUTPUT_MESSAGES
from vtms_ecu.canio.faults import FaultFlag
from vtms_ecu.canio.si import to_dbc
from vtms_ecu.errors import DataError
from vtms_ecu.recordings.frames import Frame
from vtms_ecu.recordings.logformats import ReadStats, read_frames
from vtms_ecu.service.core import ServiceCore

__all__ = [
    "RESULT_INPUTS",
    "RESULT_OUTPUTS",
    "ReplayResult",
    "replay",
    "replay_frames",
    "tick_origin",
]

RESULT_OUTPUTS: tuple[str, ...] = tuple(s for m in OUTPUT_MESSAGES for s in CONTRACT_SIGNALS[m])
RESULT_INPUTS: tuple[str, ...] = tuple(s for m in INPUT_MESSAGES for s in CONTRACT_SIGNALS[m])
_NS = 1_000_000_000


@dataclass
class ReplayResult:
    table: pd.DataFrame
    counters: dict[str, int]
    read: ReadStats
    duration_s: float
    ticks: int
    before_origin: int  # input frames older than the first tick, not fed
    timing_s: dict[str, float] = field(default_factory=dict)  # wall time by stage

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
) -> ReplayResult:
    """Run the logs through ``core``, ticks from ``origin`` (ns, ``"auto"`` or ``"first-frame"``).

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
    frames = read_frames(paths, core.receive_ids, stats)
    return replay_frames(frames, core, origin_ns=origin_ns, progress=progress, stats=stats)


def replay_frames(
    frames: Iterable[Frame],
    core: ServiceCore,
    *,
    origin_ns: int | None = None,
    progress: Callable[[float], None] | None = None,
    stats: ReadStats | None = None,
) -> ReplayResult:
    """:func:`replay` for frames in time order (e.g. :func:`~vtms_ecu.recordings.table_frames`
    without a file); ``origin_ns`` None: the first frame. Frames of other IDs are ignored."""
    stats = stats if stats is not None else ReadStats()
    db = core.db
    decoders = {}
    for name in OUTPUT_MESSAGES:
        message = db.get_message_by_name(name)
        decoders[message.frame_id] = (name, message.decode_simple)  # type: ignore[assignment]
    input_ids = core.receive_ids
    out_index = {name: i for i, name in enumerate(RESULT_OUTPUTS)}
    in_index = {name: i for i, name in enumerate(RESULT_INPUTS)}
    latest = core.latest_inputs  # live: the latest used value of each input, SI
    decoded_inputs = np.full(len(RESULT_INPUTS), np.nan)
    used = [False]  # an input frame was used since the last result row
    rows_t: list[int] = []
    rows_out: list[list[float]] = []
    rows_in: list[np.ndarray] = []
    period = core.period_ns
    on_data = core.on_data
    tick = core.tick
    next_ns = origin_ns
    before_origin = 0
    ticks = 0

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
        if used[0]:
            used[0] = False
            # The inputs in the contract's DBC units, whatever the input map read them from.
            for signals in to_dbc(latest).values():
                for signal, value in signals.items():
                    decoded_inputs[in_index[signal]] = value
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
        if input_ids is not None and frame.arbitration_id not in input_ids:
            continue  # the daemon's receive filter
        t_ns = frame.t_ns
        if next_ns is None:
            next_ns = origin_ns = t_ns
        elif t_ns < origin_ns:  # type: ignore[operator]
            before_origin += 1
            continue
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
        if on_data(frame.arbitration_id, frame.data, t_ns, frame.is_extended):
            used[0] = True
        t_rx += perf() - t0
    if next_ns is None:
        names = ", ".join(m.name for m in core.input_map.messages) or "polled PIDs"
        raise DataError(f"no input frames ({names}) to replay")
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
        "ServiceMode",
        "FaultFlags",
    ):
        table[name] = table[name].astype(np.int64)
    return ReplayResult(
        table=table,
        counters=core.counters(),
        read=stats,
        duration_s=(next_ns - origin_ns) / _NS,  # type: ignore[operator]
        ticks=ticks,
        before_origin=before_origin,
        timing_s={
            "read_s": cpu_total - t_rx - t_tick - t_pub,  # log reading and ID filtering
            "decode_s": t_rx,  # core.on_data: E2E, cantools decoding, SI, supervision
            "model_s": t_tick,  # core.tick: supervision, model step, output encoding
            "results_s": t_pub,  # result rows (decoding the published frames)
            "total_s": t_total,  # wall time
            "cpu_s": cpu_total,  # CPU time of the whole run; the stages above add up to it
        },
    )
