"""accuracy.json, the compact text table and a plot per route."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from vtms_ecu.errors import DataError

from .evaluate import RouteResult

_SHORT = {
    "ValveBridgeTemp": "ValveBridge",
    "StagnantCoolantTemp": "StagnantCoolant",
    "CoolantTempEngineOutModel": "CoolantOutModel",
    "OilTempModel": "OilModel",
}


def _clean(x: object) -> object:
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json(results: list[RouteResult], path: Path, header: dict[str, object]) -> None:
    doc = header | {"routes": [r.summary for r in results]}
    try:
        path.write_text(json.dumps(_clean(doc), indent=2, allow_nan=False) + "\n")
    except OSError as exc:
        raise DataError(f"{path}: cannot write ({exc})") from exc


def _fmt(x: object, spec: str, pct: bool = False) -> str:
    if x is None:
        return "n/a"
    return f"{100 * float(x):.0f}%" if pct else format(float(x), spec)  # type: ignore[arg-type]


def table_lines(results: list[RouteResult]) -> list[str]:
    """One row per route, output and what it is scored against (qualifiers 0-2, all phases)."""
    head = (
        f"{'route':30s} {'output':15s} {'vs':5s} {'ticks':>6s} {'RMSE':>6s} {'max':>6s} "
        f"{'bias':>6s} {'in2s':>5s} {'2s':>5s} {'Valid':>5s} {'V>3s':>5s}"
    )
    lines = [head, "-" * len(head)]
    for r in results:
        shares = r.summary["qualifier_share"]
        for s in r.summary["scores"]:  # type: ignore[attr-defined]
            m = s["phases"]["all"]["all"]
            share = shares.get(s["output"])  # type: ignore[union-attr]
            lines.append(
                f"{r.name[:30]:30s} {_SHORT[s['output']]:15s} "
                f"{'ref' if s['against'] == 'reference' else 'truth':5s} {m['n']:6d} "
                f"{_fmt(m['rmse_K'], '6.2f'):>6s} {_fmt(m['max_abs_K'], '6.1f'):>6s} "
                f"{_fmt(m['bias_K'], '+6.2f'):>6s} {_fmt(m['within_2sigma'], '', True):>5s} "
                f"{_fmt(m.get('median_band_K'), '5.1f'):>5s} "
                f"{_fmt(share['0'] if share else None, '', True):>5s} "
                f"{_fmt(s['valid_beyond_3sigma'], '', True):>5s}"
            )
        for f in r.summary["flags"]:  # type: ignore[attr-defined]
            lines.append(
                f"  excluded: {f['column']} {f['samples']} samples ({f['reason']}"
                + (f": {f['detail']}" if f["detail"] else "")
                + f", {f['first_s']:.0f}-{f['last_s']:.0f} s)"
            )
    return lines


def sigma_lines(results: list[RouteResult]) -> list[str]:
    """The sigma's figures against the truth, a Markdown table (docs/sigma.md): within 2 sigma
    and median 2-sigma band on the ticks with qualifier 0 or 1, Valid share, Valid ticks
    beyond 3 sigma, RMSE (qualifiers 0-2)."""
    lines = [
        "| route | output | within 2 sigma, qualifier 0/1 | median 2-sigma band | Valid "
        "| Valid beyond 3 sigma | RMSE |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in results:
        shares = r.summary["qualifier_share"]
        for s in r.summary["scores"]:  # type: ignore[attr-defined]
            if s["against"] != "truth":
                continue
            judged = s.get("qualifier_0_1") or {}
            share = shares.get(s["output"])  # type: ignore[union-attr]
            within = judged.get("within_2sigma")
            beyond = s["valid_beyond_3sigma"]
            lines.append(
                f"| {r.name} | {s['output']} | "
                f"{'n/a' if within is None else f'{100 * within:.1f} %'} | "
                f"{_fmt(judged.get('median_band_K'), '.1f')} K | "
                f"{_fmt(share['0'] if share else None, '', True)} | "
                f"{'n/a' if beyond is None else f'{100 * beyond:.2f} %'} | "
                f"{_fmt(s['phases']['all']['all']['rmse_K'], '.1f')} K |"
            )
    return lines


def phase_lines(results: list[RouteResult]) -> list[str]:
    """RMSE / max |error| [K] per operating phase (qualifiers 0-2), one row per score."""
    phases = ("warm_up", "hot", "engine_off")
    head = f"{'route':30s} {'output':15s} {'vs':5s} " + " ".join(f"{p:>17s}" for p in phases)
    lines = [head, "-" * len(head)]
    for r in results:
        for s in r.summary["scores"]:  # type: ignore[attr-defined]
            cells = []
            for phase in phases:
                m = s["phases"][phase]["all"]
                cells.append(
                    f"{_fmt(m['rmse_K'], '.2f')} / {_fmt(m['max_abs_K'], '.1f')} ({m['n']})"
                    if m["n"]
                    else "-"
                )
            lines.append(
                f"{r.name[:30]:30s} {_SHORT[s['output']]:15s} "
                f"{'ref' if s['against'] == 'reference' else 'truth':5s} "
                + " ".join(f"{c:>17s}" for c in cells)
            )
    return lines


def plot_route(result: RouteResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [s for s in result.series if s.reference or s.truth is not None]
    if not shown:
        return
    fig, axes = plt.subplots(len(shown), 1, figsize=(11, 2.8 * len(shown)), sharex=True)
    axes = np.atleast_1d(axes)
    for ax, s in zip(axes, shown, strict=True):
        x = s.time_s / 60
        ax.plot(x, s.published, lw=1.1, label=f"{s.output} (published)")
        if s.sigma is not None:
            ax.fill_between(
                x, s.published - 2 * s.sigma, s.published + 2 * s.sigma, alpha=0.2, lw=0,
                label="published +- 2 sigma",
            )  # fmt: skip
        shown_y = [s.published[np.isfinite(s.published)]]
        for column, (t, y, usable) in s.reference.items():
            ax.plot(t / 60, np.where(usable, y, np.nan), "k", lw=0.7, label=f"{column} (reference)")
            shown_y.append(y[usable & np.isfinite(y)])
        if s.truth is not None:
            ax.plot(x, s.truth, "--", color="tab:red", lw=0.9, label="truth")
            shown_y.append(s.truth)
        values = np.concatenate(shown_y)
        if values.size:
            pad = 0.05 * max(np.ptp(values), 1.0)
            ax.set_ylim(values.min() - pad, values.max() + pad)
        for column, (t, _, usable) in s.reference.items():
            if (~usable).any():  # excluded samples as a rug on the lower edge
                low = ax.get_ylim()[0]
                ax.plot(t[~usable] / 60, np.full((~usable).sum(), low), "|", color="tab:gray",
                        ms=8, label=f"{column} excluded")  # fmt: skip
        ax.set_ylabel("degC")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    axes[0].set_title(f"vtms-ecu accuracy: {result.name}")
    axes[-1].set_xlabel("time [min]")
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=100)
    except OSError as exc:
        raise DataError(f"{path}: cannot write the plot ({exc})") from exc
    finally:
        plt.close(fig)
