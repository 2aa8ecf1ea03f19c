"""Receive timestamps on real SocketCAN (vcan0): a frame read late is stamped when the kernel
received it (issue 23, 4). Runs inside ../shared/vcan/run-in-vcan.sh (VCAN_GUEST=1)."""

from __future__ import annotations

import itertools
import os
import time

import can
import pytest

from vtms_ecu.service.daemon import ReceiveTime

pytestmark = [
    pytest.mark.vcan,
    pytest.mark.skipif(os.environ.get("VCAN_GUEST") != "1", reason="needs run-in-vcan.sh"),
]

S = 1_000_000_000


def test_a_receive_backlog_keeps_the_kernel_times() -> None:
    rx_bus = can.Bus(interface="socketcan", channel="vcan0")
    tx_bus = can.Bus(interface="socketcan", channel="vcan0")
    try:
        sent_mono = []
        for i in range(20):
            tx_bus.send(
                can.Message(arbitration_id=0x100, data=bytes([i] * 8), is_extended_id=False)
            )
            sent_mono.append(time.monotonic_ns())
        time.sleep(0.3)  # the backlog: the loop was busy for 300 ms
        receive_time = ReceiveTime()
        got = []
        for _ in range(20):
            msg = rx_bus.recv(1.0)
            assert msg is not None
            got.append(receive_time(msg, time.monotonic_ns()))
    finally:
        rx_bus.shutdown()
        tx_bus.shutdown()
    assert receive_time.fallbacks == 0
    # Each frame on the monotonic clock where it was sent, not 300 ms later when read.
    # Tolerance 50 ms: the guest's slow syscalls between send, stamp and clock reads.
    errors_ms = [(t - sent) / 1e6 for t, sent in zip(got, sent_mono, strict=True)]
    assert max(map(abs, errors_ms)) < 50, errors_ms
    assert all(b >= a for a, b in itertools.pairwise(got))
    assert time.monotonic_ns() - got[-1] > 250_000_000
