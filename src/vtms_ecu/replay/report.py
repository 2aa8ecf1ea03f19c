"""Replay results: writing the table, the summary lines, the plot (pandas/matplotlib edge)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from vtms_ecu.canio.faults import FaultFlag
from vtms_ecu.errors import DataError

if TYPE_CHECKING:
    from cantools.database import Database

from .engine import ReplayResult

__all__ = ["plot_result", "summary_lines", "write_table"]

_TEMPS = ("StagnantCoolantTemp", "ValveBridgeTemp", "CoolantTempEngineOutModel", "OilTempModel")


def write_table(result: ReplayResult, path: str | Path, db: Database | None = None) -> None:
    """``.parquet``, ``.csv`` or ``.mf4`` by the suffix of ``path``, with units and start time
    (:mod:`vtms_ecu.replay.results`; ``db`` gives the units, the packaged DBC by default)."""
    from .results import write_results

    write_results(result, path, db)


def summary_lines(result: ReplayResult) -> list[str]:
    c = result.counters
    rejected = {
        key.removeprefix("rx."): n
        for key, n in c.items()
        if n
        and key.startswith("rx.")
        and key.count(".") == 2
        and not key.endswith((".ok", ".initial", ".ok_some_lost"))
    }
    lines = [
        f"duration {result.duration_s:.1f} s of log, {result.ticks} ticks, "
        f"{len(result.table)} published rows",
        f"frames used {c.get('rx.used', 0)}, rejected {c.get('rx.rejected', 0)}"
        + (f" ({', '.join(f'{k} {n}' for k, n in sorted(rejected.items()))})" if rejected else ""),
    ]
    read_skips = dict(result.read.skipped)
    if result.before_origin:
        read_skips["before the service started"] = result.before_origin
    if read_skips:
        lines.append(
            "frames not fed: " + ", ".join(f"{k} {n}" for k, n in sorted(read_skips.items()))
        )
    if result.read.gaps:
        longest = max(result.read.gaps, key=lambda g: g[1])
        n_gaps = len(result.read.gaps)
        lines.append(f"gaps > 1 s: {n_gaps} (longest {longest[1]:.1f} s at {longest[0]:.1f} s)")
    shown = result.discontinuities[:10]
    lines.extend(d.describe() for d in shown)
    if len(result.discontinuities) > len(shown):
        lines.append(f"... {len(result.discontinuities) - len(shown)} more discontinuities")
    faults = result.faults_seen
    names = [f.name for f in FaultFlag if f & faults and f.name]
    lines.append(f"faults seen: {', '.join(names) if names else 'none'}")
    t = result.table
    for name in _TEMPS:
        if len(t):
            lines.append(f"  {name:27s} {t[name].min():7.1f} .. {t[name].max():7.1f} degC")
    if len(t):
        modes = t["ServiceMode"].value_counts().sort_index()
        lines.append("ServiceMode rows: " + ", ".join(f"{m}: {n}" for m, n in modes.items()))
    return lines


def plot_result(result: ReplayResult, path: str | Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = result.table
    fig, (ax, ax2) = plt.subplots(
        2, 1, figsize=(11, 7), sharex=True, gridspec_kw={"height_ratios": [3, 1]}
    )
    x = t["time_s"] / 60
    for name in _TEMPS:
        ax.plot(x, t[name], label=name, lw=1.2)
    ax.plot(x, t["CoolantTempEngineOut"], "k--", lw=1, label="CoolantTempEngineOut (measured)")
    ax.set_ylabel("temperature [degC]")
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    ax.set_title(title or "vtms-ecu replay")
    ax2.plot(x, t["EngineSpeed"] / 1000, lw=0.8, label="EngineSpeed [1000 rpm]")
    ax2.plot(x, t["BMEP"], lw=0.8, label="BMEP [bar]")
    ax2.step(x, t["ServiceMode"], where="post", lw=1, label="ServiceMode")
    ax2.set_xlabel("time [min]")
    ax2.legend(fontsize=8, loc="upper right")
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise DataError(f"{path}: cannot write the plot ({exc})") from exc
    finally:
        plt.close(fig)
