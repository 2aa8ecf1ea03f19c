"""Simulated traffic for the replay tests: the input messages of a short drive plus noise."""

from __future__ import annotations

import numpy as np
import pandas as pd

from vtms_ecu.recordings import Frame


def drive_table(duration_s: float = 60.0) -> pd.DataFrame:
    t = np.arange(0, duration_s + 1, 1.0)
    return pd.DataFrame(
        {
            "time_s": t,
            "engine_speed_rpm": 1500 + 600 * np.sin(t / 9),
            "bmep_bar": 6 + 4 * np.sin(t / 7),
            "vehicle_speed_kmh": 60 + 20 * np.sin(t / 11),
            "ambient_temp_degC": 15.0,
            "engine_running": 1.0,
            "coolant_engine_out_degC": 15 + t / 4,
        }
    )


def noise_frames(duration_s: float, rate_hz: float, seed: int = 1) -> list[Frame]:
    """Unrelated traffic: other standard IDs with random payloads, evenly spaced."""
    rng = np.random.default_rng(seed)
    n = int(duration_s * rate_hz)
    ids = rng.choice(np.array([0x080, 0x1A0, 0x2F0, 0x350, 0x7DF]), n)
    data = rng.integers(0, 256, (n, 8), dtype=np.uint8)
    step_ns = round(1e9 / rate_hz)
    return [Frame(int(1_000_000 + i * step_ns), int(ids[i]), bytes(data[i])) for i in range(n)]
