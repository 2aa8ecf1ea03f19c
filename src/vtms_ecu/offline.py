"""Offline runs of the model without CAN: a drive cycle through the driver and the network.

Shared by `vtms-ecu simulate` and `vtms-ecu bench`; the CLI does the printing.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from vtms_ecu.cycles import load_cycle
from vtms_ecu.model.driver import drive
from vtms_ecu.model.network import Model, State
from vtms_ecu.model.params import NODES
from vtms_ecu.model.simulate import FLOW_CHANNELS, Result, Trace, simulate, summarize
from vtms_ecu.vehicle import Vehicle

ZERO_DEGC_K = 273.15


def cycle_trace(
    vehicle: Vehicle, cycle: str, ambient_K: float, engine_off: bool | None = None
) -> Trace:
    """Drive `cycle` with the vehicle's driver model; `engine_off` overrides the hybrid flag."""
    time_s, speed = load_cycle(cycle)
    driveline = vehicle.driveline
    if engine_off is not None:
        driveline = dataclasses.replace(driveline, hybrid_engine_off=engine_off)
    return Trace.from_drive(drive(time_s, speed, driveline), ambient_K)


def run_cycle(
    vehicle: Vehicle,
    cycle: str,
    ambient_K: float,
    dt_s: float | None = None,
    initial_K: float | None = None,
    engine_off: bool | None = None,
) -> tuple[Trace, Result]:
    trace = cycle_trace(vehicle, cycle, ambient_K, engine_off)
    initial = State.uniform(initial_K if initial_K is not None else ambient_K)
    return trace, simulate(Model(vehicle.thermal), trace, dt_s or vehicle.dt_s, initial)


def write_outputs(
    out_dir: Path, trace: Trace, result: Result, meta: dict[str, object]
) -> dict[str, object]:
    """timeseries.csv, plot.png and summary.json in out_dir; returns the summary."""
    import pandas as pd

    out_dir.mkdir(parents=True, exist_ok=True)
    t = result.time_s
    cols: dict[str, np.ndarray] = {"time_s": t}
    cols["vehicle_speed_kmh"] = np.interp(t, trace.time_s, trace.vehicle_speed_m_s) * 3.6
    cols["engine_speed_rpm"] = np.interp(t, trace.time_s, trace.engine_speed_rad_s) * 30 / np.pi
    cols["bmep_bar"] = np.interp(t, trace.time_s, trace.bmep_Pa) / 1e5
    for i, name in enumerate(NODES):
        cols[f"temp_{name}_degC"] = result.temps_K[:, i] - ZERO_DEGC_K
    cols["thermostat_pellet_degC"] = result.pellet_K - ZERO_DEGC_K
    cols["thermostat_opening"] = result.opening
    for name in FLOW_CHANNELS:
        cols[name] = result.channels[name]
    cols["heat_input_cum_MJ"] = result.heat_in_J / 1e6
    cols["stored_cum_MJ"] = result.stored_J / 1e6
    cols["rejected_cum_MJ"] = result.rejected_J / 1e6
    pd.DataFrame(cols).to_csv(out_dir / "timeseries.csv", index=False, float_format="%.6g")
    summary: dict[str, object] = {**meta, **summarize(result)}
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    plot_run(out_dir / "plot.png", trace, result, str(meta.get("title", "")))
    return summary


def plot_run(path: Path, trace: Trace, result: Result, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = result.time_s
    fig, axes = plt.subplots(4, 1, figsize=(11, 12), sharex=True, height_ratios=[3, 3, 1.4, 2])
    ax = axes[0]
    for name, style in (
        ("valve_bridge", "r-"),
        ("fire_deck", "m-"),
        ("head_body", "y-"),
        ("block_liner", "k-"),
        ("crankcase", "k:"),
    ):
        ax.plot(t, result.node(name) - ZERO_DEGC_K, style, lw=1.2, label=name.replace("_", " "))
    ax.set_ylabel("metal [°C]")
    ax.legend(loc="upper left", ncol=3, fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1]
    for name, style in (
        ("head_jacket", "r-"),
        ("engine_outlet", "b-"),
        ("block_jacket", "c-"),
        ("radiator", "g-"),
        ("heater", "g:"),
        ("oil", "k--"),
    ):
        label = (
            "head jacket (stagnant coolant)" if name == "head_jacket" else name.replace("_", " ")
        )
        ax.plot(t, result.node(name) - ZERO_DEGC_K, style, lw=1.2, label=label)
    ax.set_ylabel("coolant, oil [°C]")
    ax.legend(loc="upper left", ncol=3, fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[2]
    ax.plot(t, result.opening, "b-", lw=1.2, label="thermostat opening")
    ax.plot(t, result.channels["fan_duty"], "g-", lw=0.8, label="fan duty")
    ax.set_ylim(-0.05, 1.05)
    ax.set_ylabel("[-]")
    ax.legend(loc="upper left", fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[3]
    for name, style in (
        ("wall_heat_W", "r-"),
        ("friction_heat_W", "m-"),
        ("radiator_heat_W", "b-"),
        ("ambient_heat_W", "k:"),
    ):
        ax.plot(
            t,
            result.channels[name] / 1e3,
            style,
            lw=0.8,
            label=name.removesuffix("_W").replace("_", " "),
        )
    ax2 = ax.twinx()
    ax2.plot(trace.time_s, trace.vehicle_speed_m_s * 3.6, color="0.6", lw=0.8)
    ax2.set_ylabel("vehicle speed [km/h]", color="0.5")
    ax.set_ylabel("heat flow [kW]")
    ax.set_xlabel("time [s]")
    ax.legend(loc="upper left", ncol=4, fontsize=8)
    ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
