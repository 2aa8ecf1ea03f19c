"""A simulated OBD-II engine ECU: Service 01 answers over ISO-TP, values from a recording.

It answers functional (0x7DF) and physical (0x7E0) single-frame requests with one positive
response holding every supported PID asked for, sent from 0x7E8 through ``can-isotp`` (its
flow control from the tester on 0x7E0). Values come from a carOBD recording (a row per ~1 s,
held), or from constants. Faults on demand: PIDs it does not support (left out of its
0x00/0x20/0x40 bitmaps, never answered), a delay before each answer (``slow_ms``), every
``drop_every``-th request unanswered, only one PID per answer (``single_pid``).

Run as a process on a bus: ``python -m vtms_ecu.service.obd_sim --channel vcan0 --recording
live1.csv`` (tests, benchmarks, HIL; it needs can-isotp, the ``obd`` extra).
"""

from __future__ import annotations

import argparse
import logging
import queue
import threading
import time
from pathlib import Path

import can
import isotp
import numpy as np

_log = logging.getLogger(__name__)
REQUEST_IDS = (0x7DF, 0x7E0)
RESPONSE_ID = 0x7E8
# The PIDs of a carOBD log (Toyota Etios): no ambient (0x46), no MAF (0x10), no oil (0x5C).
CAROBD_PIDS = (0x04, 0x05, 0x0C, 0x0D)


def read_carobd(path: Path) -> dict[str, np.ndarray]:
    """time_s (from the first row), rpm, speed_kmh, load_pct, coolant_degC of a carOBD CSV
    (the last row of each time stamp, gaps held)."""
    import pandas as pd

    df = pd.read_csv(path, skipinitialspace=True, index_col=False)
    cols = {c.split("(")[0].strip().upper(): c for c in df.columns}
    pick = {
        "time_s": cols["ENGINE_RUN_TINE"],
        "rpm": cols["ENGINE_RPM"],
        "speed_kmh": cols["VEHICLE_SPEED"],
        "load_pct": cols["ENGINE_LOAD"],
        "coolant_degC": cols["COOLANT_TEMPERATURE"],
    }
    out = pd.DataFrame({k: pd.to_numeric(df[c], errors="coerce") for k, c in pick.items()})
    out = out.ffill().dropna().drop_duplicates("time_s", keep="last")
    out["time_s"] -= out["time_s"].iloc[0]  # from the first row, as `vtms-ecu import` does
    return {k: out[k].to_numpy(float) for k in pick}


class ObdEcu:
    def __init__(
        self,
        bus: can.BusABC,
        recording: dict[str, np.ndarray] | None = None,
        *,
        supported: tuple[int, ...] = CAROBD_PIDS,
        slow_ms: float = 0.0,
        drop_every: int = 0,
        single_pid: bool = False,
        values: dict[int, int] | None = None,
        start_s: float = 0.0,
    ) -> None:
        self.bus = bus
        self.recording = recording
        self.supported = set(supported)
        self.slow_s = slow_ms / 1e3
        self.drop_every = drop_every
        self.single_pid = single_pid
        self.values = values or {0x0C: 2000 * 4, 0x0D: 50, 0x04: 100, 0x05: 90 + 40}
        self.start_s = start_s
        self.requests = 0
        self.answered = 0
        self._t0 = time.monotonic()
        self._stop = threading.Event()
        self._notifier = can.Notifier(bus, [self._on_message], timeout=0.05)
        address = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=RESPONSE_ID, rxid=0x7E0)
        self.stack = isotp.NotifierBasedCanStack(
            bus, self._notifier, address=address,
            params={"tx_padding": 0xAA, "stmin": 0, "blocksize": 0},
        )  # fmt: skip
        self.stack.start()
        self._queue: queue.Queue[tuple[float, bytes]] = queue.Queue()
        self._sender = threading.Thread(target=self._send_loop, daemon=True)
        self._sender.start()

    def now_s(self) -> float:
        return self.start_s + time.monotonic() - self._t0

    def raw(self, pid: int) -> bytes:
        if self.recording is not None:
            r = self.recording
            i = max(int(np.searchsorted(r["time_s"], self.now_s(), side="right")) - 1, 0)
            rpm, kmh, load, coolant = (
                r["rpm"][i], r["speed_kmh"][i], r["load_pct"][i], r["coolant_degC"][i]
            )  # fmt: skip
            table = {
                0x0C: round(rpm * 4),
                0x0D: round(kmh),
                0x04: round(load * 255 / 100),
                0x05: round(coolant + 40),
            }
        else:
            table = self.values
        value = int(table.get(pid, 0))
        length = 2 if pid in (0x0C, 0x10, 0x43) else 1
        return max(0, min(value, 256**length - 1)).to_bytes(length, "big")

    def bitmap(self, base: int) -> bytes:
        bits = 0
        for k in range(32):
            pid = base + 1 + k
            if pid in self.supported or (
                pid in (0x20, 0x40) and any(p > pid for p in self.supported)
            ):
                bits |= 1 << (31 - k)
        return bits.to_bytes(4, "big")

    def _on_message(self, msg: can.Message) -> None:
        if msg.arbitration_id not in REQUEST_IDS or msg.is_extended_id:
            return
        data = bytes(msg.data)
        n = data[0] & 0x0F
        if data[0] >> 4 != 0 or n < 2 or data[1] != 0x01:
            return  # not a Service 01 single frame
        self.requests += 1
        if self.drop_every and self.requests % self.drop_every == 0:
            return
        answer = bytearray([0x41])
        for pid in data[2 : 1 + n]:
            if pid in (0x00, 0x20, 0x40):
                answer += bytes([pid]) + self.bitmap(pid)
            elif pid in self.supported:
                answer += bytes([pid]) + self.raw(pid)
            if self.single_pid and len(answer) > 1:
                break
        if len(answer) > 1:
            self._queue.put((time.monotonic() + self.slow_s, bytes(answer)))

    def _send_loop(self) -> None:
        """Answers in due order; blocks on the queue (no polling loop: the vcan guest has one
        CPU for this, the daemon and candump)."""
        while not self._stop.is_set():
            try:
                due, payload = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            delay = due - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)
            deadline = time.monotonic() + 1.0
            while self.stack.transmitting() and time.monotonic() < deadline:
                self._stop.wait(0.002)  # the previous answer's consecutive frames
            self.stack.send(payload)
            self.answered += 1

    def stop(self) -> None:
        self._stop.set()
        self._sender.join(timeout=2)
        self.stack.stop()
        self._notifier.stop()


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--interface", default="socketcan")
    p.add_argument("--recording", type=Path)
    p.add_argument("--start-s", type=float, default=0.0)
    p.add_argument("--slow-ms", type=float, default=0.0)
    p.add_argument("--drop-every", type=int, default=0)
    p.add_argument("--duration", type=float, default=600.0)
    args = p.parse_args()
    bus = can.Bus(interface=args.interface, channel=args.channel)
    recording = read_carobd(args.recording) if args.recording else None
    ecu = ObdEcu(bus, recording, slow_ms=args.slow_ms, drop_every=args.drop_every,
                 start_s=args.start_s)  # fmt: skip
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    # The wall-clock time of recording time start_s, for comparisons with the recording.
    _log.info("obd_ecu_started t0_unix=%.6f", time.time() - (ecu.now_s() - args.start_s))
    try:
        time.sleep(args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        ecu.stop()
        bus.shutdown()
        _log.info("obd_ecu_stopped requests=%d answered=%d", ecu.requests, ecu.answered)


if __name__ == "__main__":
    main()
