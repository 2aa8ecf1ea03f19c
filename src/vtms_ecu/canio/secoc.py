"""Authenticated frames in the manner of AUTOSAR SecOC: AES-CMAC over a freshness value.

A secured frame is ``authentic payload | truncated freshness value | truncated MAC``. The MAC is
AES-CMAC (the ``cryptography`` package) over ``data ID (2 bytes, big-endian) | authentic
payload | full freshness value (8 bytes, big-endian)``, truncated to ``mac_bits``; the frame
carries the low ``freshness_bits`` of the sender's freshness counter, which only ever grows.

The receiver keeps the highest freshness value it accepted (``latest``) and rebuilds the full
value of each frame from its truncated bits: the smallest value above ``latest`` with those low
bits (AUTOSAR's construction), then up to ``epochs_ahead`` further epochs when frames were lost.
The frame is used only when its MAC verifies over that value. A frame whose MAC verifies over a
value at or below ``latest`` is ``REPLAYED``; any other MAC failure is ``NOT_AUTHENTIC``. Neither
moves ``latest``, so no recorded frame is ever accepted twice. ``latest`` survives a restart
only through the map's ``freshness_file`` (saved by the service).
"""

from __future__ import annotations

import hmac
from collections.abc import Mapping
from typing import TYPE_CHECKING

from .e2e import E2EStatus

if TYPE_CHECKING:
    from .protection import SecOcSpec

__all__ = ["SecOcCheck", "SecOcProtector", "secoc_mac"]

_FV_BYTES = 8


def _cmac(key: bytes):  # type: ignore[no-untyped-def]
    from cryptography.hazmat.primitives.ciphers import algorithms

    return algorithms.AES(key)


def secoc_mac(algorithm: object, data_id: int, authentic: bytes, freshness: int, n: int) -> bytes:
    """The first ``n`` bytes of AES-CMAC over data ID, authentic payload and freshness."""
    from cryptography.hazmat.primitives.cmac import CMAC

    mac = CMAC(algorithm)  # type: ignore[arg-type]
    mac.update(data_id.to_bytes(2, "big") + authentic + freshness.to_bytes(_FV_BYTES, "big"))
    return mac.finalize()[:n]


class _Layout:
    __slots__ = ("auth", "fv", "length", "mac", "modulo")

    def __init__(self, spec: SecOcSpec, length: int) -> None:
        if spec.freshness_bits % 8 or spec.mac_bits % 8:
            raise ValueError("freshness_bits and mac_bits must be whole bytes")
        self.fv = spec.freshness_bits // 8
        self.mac = spec.mac_bits // 8
        self.length = length
        self.auth = length - self.fv - self.mac
        if self.auth < 1:
            raise ValueError(
                f"a {length}-byte frame has no room for {self.fv} freshness and {self.mac} MAC "
                "bytes"
            )
        self.modulo = 1 << spec.freshness_bits


class SecOcCheck:
    """Receiver side: MAC and freshness of each frame (see the module docstring)."""

    __slots__ = ("_algorithm", "_data_id", "_epochs", "_layout", "latest")
    statuses = (
        E2EStatus.OK,
        E2EStatus.OK_SOME_LOST,
        E2EStatus.REPLAYED,
        E2EStatus.NOT_AUTHENTIC,
        E2EStatus.WRONG_LENGTH,
    )

    def __init__(self, spec: SecOcSpec, length: int) -> None:
        self._layout = _Layout(spec, length)
        self._algorithm = _cmac(spec.key)
        self._data_id = spec.data_id
        self._epochs = spec.epochs_ahead
        #: The highest freshness value accepted so far.
        self.latest = spec.freshness_start

    def reset(self) -> None:
        """Nothing to forget: the freshness value must never go back (not even on a timeout)."""

    def check(self, payload: bytes, raw: Mapping[str, float]) -> E2EStatus:
        lay = self._layout
        if len(payload) != lay.length:
            return E2EStatus.WRONG_LENGTH
        authentic = bytes(payload[: lay.auth])
        truncated = int.from_bytes(payload[lay.auth : lay.auth + lay.fv], "big")
        mac = bytes(payload[lay.auth + lay.fv :])
        latest, modulo = self.latest, lay.modulo
        candidate = (latest - latest % modulo) | truncated
        if candidate <= latest:
            candidate += modulo
        for _ in range(self._epochs + 1):
            if self._verifies(authentic, candidate, mac):
                self.latest = candidate
                return E2EStatus.OK if candidate == latest + 1 else E2EStatus.OK_SOME_LOST
            candidate += modulo
        # Not authentic for any future value: a recorded frame, or a forged one?
        old = (latest - latest % modulo) | truncated
        if old > latest:
            old -= modulo
        for _ in range(self._epochs + 1):
            if old < 0:
                break
            if self._verifies(authentic, old, mac):
                return E2EStatus.REPLAYED
            old -= modulo
        return E2EStatus.NOT_AUTHENTIC

    def _verifies(self, authentic: bytes, freshness: int, mac: bytes) -> bool:
        expected = secoc_mac(self._algorithm, self._data_id, authentic, freshness, len(mac))
        return hmac.compare_digest(expected, mac)


class SecOcProtector:
    """Sender side (for simulators and tests): appends freshness and MAC to the payload."""

    __slots__ = ("_algorithm", "_data_id", "_layout", "freshness")

    def __init__(self, spec: SecOcSpec, length: int, freshness: int = 0) -> None:
        self._layout = _Layout(spec, length)
        self._algorithm = _cmac(spec.key)
        self._data_id = spec.data_id
        #: The freshness value of the last secured frame.
        self.freshness = freshness

    @property
    def authentic_length(self) -> int:
        return self._layout.auth

    def secure(self, authentic: bytes) -> bytes:
        """The secured frame for ``authentic`` (its first ``authentic_length`` bytes)."""
        lay = self._layout
        self.freshness += 1
        auth = bytes(authentic[: lay.auth]).ljust(lay.auth, b"\0")
        fv = (self.freshness % lay.modulo).to_bytes(lay.fv, "big")
        mac = secoc_mac(self._algorithm, self._data_id, auth, self.freshness, lay.mac)
        return auth + fv + mac
