"""The fleet report: Markdown with PNG plots from a fleet job's summary (and a calibration).

report.md        totals, error distribution, worst recordings, faults, warm-up, effects
errors.png       coolant engine-out RMSE over the recordings (before/after a calibration)
warmup.png       time to reach 80 degC against the mean ambient temperature
"""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import pandas as pd

WORST = 5


def write_report(
    summary: pd.DataFrame, out: Path, calibration_dir: Path | None = None, title: str = ""
) -> Path:
    """report.md and its plots in `out`; returns the Markdown file's path."""
    import pandas as pd

    out.mkdir(parents=True, exist_ok=True)
    ok = summary[summary["status"] == "ok"] if len(summary) else summary
    failed = summary[summary["status"] != "ok"] if len(summary) else summary
    cal = _read_calibration(calibration_dir)
    errors = cal[1] if cal else None
    lines = [f"# Fleet report{': ' + title if title else ''}", ""]
    hours = float(ok["duration_s"].sum()) / 3600 if "duration_s" in ok else 0.0
    vehicles = sorted(str(v) for v in ok.get("vehicle", pd.Series(dtype=str)).unique())
    lines += [
        f"- recordings: {len(summary)} ({len(ok)} processed, {len(failed)} failed)",
        f"- recorded time: {hours:.2f} h",
        f"- vehicles: {', '.join(vehicles) or '-'}",
        "",
        "## Coolant engine-out error over the recordings",
        "",
    ]
    rmse = _numbers(ok, "rmse_K")
    if rmse.size:
        q = np.percentile(rmse, [50, 90, 100])
        lines += [
            f"RMSE model vs measured over {rmse.size} recordings: median {q[0]:.2f} K, "
            f"90th percentile {q[1]:.2f} K, worst {q[2]:.2f} K.",
            "",
            "![errors](errors.png)",
            "",
        ]
        _plot_errors(out / "errors.png", rmse, errors)
        lines += ["## Worst recordings", "", "| recording | vehicle | RMSE [K] | max [K] | tags |"]
        lines += ["|---|---|---:|---:|---|"]
        for _, row in ok.sort_values("rmse_K", ascending=False).head(WORST).iterrows():
            lines.append(
                f"| {row['recording']} | {row.get('vehicle', '')} | {row['rmse_K']:.2f} | "
                f"{row.get('max_abs_K', float('nan')):.2f} | {row.get('tags', '') or ''} |"
            )
        lines.append("")
    else:
        lines += ["No recording has a measured coolant temperature.", ""]
    lines += ["## Faults seen", ""]
    faults = Counter(
        f
        for text in ok.get("faults", pd.Series(dtype=str)).fillna("")
        for f in str(text).split(";")
        if f
    )
    if faults:
        lines += ["| fault | recordings |", "|---|---:|"]
        lines += [f"| {name} | {n} |" for name, n in faults.most_common()]
    else:
        lines.append("No fault flag was raised in any processed recording.")
    lines.append("")
    modes = Counter(
        m
        for text in ok.get("modes", pd.Series(dtype=str)).fillna("")
        for m in str(text).split(";")
        if m
    )
    if modes:
        lines += [
            "Service modes seen: "
            + ", ".join(f"{m} in {n}" for m, n in modes.most_common())
            + " recordings.",
            "",
        ]
    if len(failed):
        lines += ["Recordings that could not be processed:", ""]
        lines += [f"- `{r['recording']}`: {r.get('reason', '')}" for _, r in failed.iterrows()]
        lines.append("")
    lines += ["## Warm-up time against ambient temperature", ""]
    if _numbers(ok, "warmup_measured_s").size or _numbers(ok, "warmup_model_s").size:
        _plot_warmup(out / "warmup.png", ok)
        lines += [
            "Time from the start until the coolant reaches 80 °C.",
            "",
            "![warm-up](warmup.png)",
            "",
        ]
        never = ok[ok["warmup_measured_s"].isna()] if "warmup_measured_s" in ok else ok.iloc[:0]
        if len(never):
            lines += [
                f"Never reached 80 °C (measured): {', '.join(map(str, never['recording']))}.",
                "",
            ]
    else:
        lines += ["No recording reaches 80 °C.", ""]
    lines += ["## Effects found", ""]
    if cal:
        report, errs = cal
        lines += _calibration_lines(report, errs)
    else:
        lines.append("No fleet calibration given (`--calibration DIR`).")
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _read_calibration(folder: Path | None):  # type: ignore[no-untyped-def]
    import pandas as pd

    if folder is None:
        return None
    report = json.loads((folder / "report.json").read_text())
    return report, pd.read_csv(folder / "errors.csv")


def _calibration_lines(report: dict, errors: pd.DataFrame) -> list[str]:  # type: ignore[type-arg]
    lines = []
    added = report.get("effects_added", [])
    if added:
        for e in added:
            params = ", ".join(f"{k} = {v:.4g}" for k, v in e["parameters"].items())
            lines.append(f"- **{e['name']}** on {e['acts_on']} ({params})")
    else:
        lines.append("No effect was significant on the validation recordings.")
    tested = report.get("effects_tested", [])
    if tested:
        lines += [
            "",
            "Effects tested (round: validation RMSE gain): "
            + ", ".join(f"{t['name']} ({t['round']}: {t['score']:+.3f} K)" for t in tested),
        ]
    lines += [
        "",
        "Fitted parameters: "
        + ", ".join(f"{k} = {v:.4g}" for k, v in report["final"]["parameters"].items()),
        "",
    ]
    suspects = report.get("suspects", [])[:5]
    if suspects:
        lines += [
            "Top suspects of the pooled residual (correlation): "
            + ", ".join(f"{s['signal']} ({s['correlation']:+.2f})" for s in suspects),
            "",
        ]
    agree = report.get("recording_consistency")
    if agree and agree.get("median") is not None:
        odd = [f"{r['recording']} ({r['scale']:.2f})" for r in agree["recordings"]
               if r["stands_out"]]  # fmt: skip
        named = ", ".join(odd[:20]) + (", ..." if len(odd) > 20 else "")
        verdict = f"standing out ({len(odd)}): {named}" if odd else "none stands out"
        lines += [
            f"Warm-up heat of each recording refitted alone: {agree['judged']} judged, median "
            f"{agree['median']:.3f} of the fitted heat; {verdict}.",
            "",
        ]
    lines += ["| role | RMSE before [K] | RMSE after [K] | max before [K] | max after [K] |"]
    lines += ["|---|---:|---:|---:|---:|"]
    for role in ("calibration", "validation"):
        b = report["baseline"]["metrics"].get(role, {}).get("coolant_engine_out_degC")
        a = report["final"]["metrics"].get(role, {}).get("coolant_engine_out_degC")
        if b and a:
            lines.append(
                f"| {role} | {b['rmse_K']:.2f} | {a['rmse_K']:.2f} | "
                f"{b['max_abs_K']:.2f} | {a['max_abs_K']:.2f} |"
            )
    lines += ["", "Per recording:", "", "| recording | role | RMSE before [K] | RMSE after [K] |"]
    lines += ["|---|---|---:|---:|"]
    for _, r in errors.iterrows():
        before, after = r["rmse_K_before"], r["rmse_K_after"]
        lines.append(f"| {r['recording']} | {r['role']} | {before:.2f} | {after:.2f} |")
    return lines


def _numbers(frame: pd.DataFrame, column: str) -> np.ndarray:
    if column not in frame:
        return np.array([])
    v = frame[column].to_numpy(dtype=np.float64)
    return v[np.isfinite(v)]


def _pyplot():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot_errors(path: Path, rmse: np.ndarray, errors: pd.DataFrame | None) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4))
    top = max(float(rmse.max()), 1e-3)
    if errors is not None:
        top = max(top, float(errors["rmse_K_before"].max()), float(errors["rmse_K_after"].max()))
    bins = np.linspace(0.0, top * 1.05, max(6, min(30, int(math.sqrt(rmse.size)) * 3)))
    if errors is not None:
        ax.hist(errors["rmse_K_before"], bins=bins, alpha=0.5, label="calibration: before")
        ax.hist(errors["rmse_K_after"], bins=bins, alpha=0.5, label="calibration: after")
    else:
        ax.hist(rmse, bins=bins, alpha=0.8, label="fleet job")
    ax.set_xlabel("coolant engine-out RMSE per recording [K]")
    ax.set_ylabel("recordings")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _plot_warmup(path: Path, ok: pd.DataFrame) -> None:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4))
    for column, style, label in (
        ("warmup_measured_s", "o", "measured"),
        ("warmup_model_s", "x", "model"),
    ):
        if column in ok:
            ax.plot(ok["ambient_mean_degC"], ok[column] / 60, style, label=label)
    ax.set_xlabel("mean ambient temperature [°C]")
    ax.set_ylabel("time to 80 °C coolant [min]")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
