"""The calibration report: report.json, report.md and PNG plots in one directory."""

from __future__ import annotations

import json
import os
import platform
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from vtms_ecu.calibration import fit as ft
from vtms_ecu.calibration import parameters as cp
from vtms_ecu.calibration.data import Recording
from vtms_ecu.calibration.loop import LoopResult

ZERO_DEGC_K = 273.15


def _round(x: Any) -> Any:
    if isinstance(x, float):
        return round(x, 5)
    if isinstance(x, dict):
        return {k: _round(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_round(v) for v in x]
    return x


def role_metrics(
    setup: ft.Setup, cand: ft.Candidate, cal: Sequence[Recording], val: Sequence[Recording]
) -> tuple[dict[str, Any], dict[str, list[ft.Prediction]]]:
    preds = {"calibration": ft.predict_all(setup, cand, cal),
             "validation": ft.predict_all(setup, cand, val)}  # fmt: skip
    out: dict[str, Any] = {}
    for role, ps in preds.items():
        chans = sorted({c for p in ps for c in p.model_K})
        out[role] = ft.metrics(ps, chans)
    return out, preds


def per_recording(preds: dict[str, list[ft.Prediction]]) -> dict[str, dict[str, Any]]:
    """Metrics per data set role, recording and channel: which trips a calibration serves.

    The role's pooled figures weigh long trips more; an engineer comparing trips (a heater
    on, a different day) needs each one's own.
    """
    out: dict[str, dict[str, Any]] = {}
    for role, ps in preds.items():
        out[role] = {}
        for p in ps:
            name = p.recording.name
            while name in out[role]:  # two files of one stem from different folders
                name += "'"
            out[role][name] = ft.metrics([p], sorted(p.model_K))
    return out


# Environment variables that pick the vector code numpy and OpenBLAS run.
KERNEL_ENV = ("NPY_DISABLE_CPU_FEATURES", "NPY_ENABLE_CPU_FEATURES", "OPENBLAS_CORETYPE")


def environment() -> dict[str, Any]:
    """What the last bits of a calibration depend on besides its inputs.

    The hot phase of a route is hypersensitive to the parameters (the thermostat's
    hysteresis, see `loop.refit`), so round-off differences of the vector code numpy picks
    for this CPU (AVX2 or AVX-512) can send a fit into another basin: the same data and
    settings calibrate differently on another machine. Recorded so that a result can be
    traced, and reproduced with the same variables (`KERNEL_ENV`) set.
    """
    try:
        from numpy._core import _multiarray_umath as mu

        simd = [k for k in mu.__cpu_dispatch__ if mu.__cpu_features__.get(k)]
        baseline = list(mu.__cpu_baseline__)
    except (ImportError, AttributeError):  # another numpy layout: leave it unrecorded
        simd, baseline = [], []

    def version(dist: str) -> str | None:
        try:
            return metadata.version(dist)
        except metadata.PackageNotFoundError:
            return None

    return {
        "vtms_ecu": version("vtms-ecu"),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": version("scipy"),
        "machine": platform.machine(),
        "numpy_simd_baseline": baseline,
        "numpy_simd_dispatched": simd,
        "kernel_env": {k: os.environ[k] for k in KERNEL_ENV if k in os.environ},
    }


def build_report(
    setup: ft.Setup,
    lr: LoopResult,
    cal: Sequence[Recording],
    val: Sequence[Recording],
    vehicle_file: str,
    consistency: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], dict[str, dict[str, list[ft.Prediction]]]]:
    file_m, file_p = role_metrics(setup, ft.Candidate(cp.defaults()), cal, val)
    base_m, base_p = role_metrics(setup, lr.baseline, cal, val)
    fin_m, fin_p = role_metrics(setup, lr.final, cal, val)
    final_fit = lr.final_fit
    final_values = {
        **lr.final.values,
        **{f"{e.name}.{k}": v for e in lr.final.effects for k, v in e.as_dict().items()},
    }
    report: dict[str, Any] = {
        "channels": list(setup.channels),
        "datasets": {"calibration": [r.name for r in cal], "validation": [r.name for r in val]},
        "uncalibrated": {
            "metrics": file_m,
            "per_recording": per_recording(file_p),
            "warm_up_80C": ft.warm_up_times(file_p["validation"]),
        },
        "baseline": {
            "parameters": lr.baseline.values,
            "uncertainty": lr.baseline_stages[-1].uncertainty,
            "correlation": lr.baseline_stages[-1].correlation,
            "stages": [
                {"stage": s, "fitted": list(r.fitted), "rmse_K": r.rmse_K, "runs": r.evaluations}
                for s, r in zip((*setup.stages(), "all"), lr.baseline_stages, strict=False)
            ],
            "metrics": base_m,
            "per_recording": per_recording(base_p),
            "warm_up_80C": ft.warm_up_times(base_p["validation"]),
        },
        "final": {
            "parameters": final_values,
            "uncertainty": final_fit.uncertainty if final_fit else {},
            "at_bound": cp.at_bound(final_values),
            "metrics": fin_m,
            "per_recording": per_recording(fin_p),
            "warm_up_80C": ft.warm_up_times(fin_p["validation"]),
        },
        "suspects": [s.as_dict() for s in lr.suspects[:15]],
        "effect_support": lr.support,
        "effects_tested": lr.tested,
        "effects_added": [
            {
                "name": e.name,
                "depends_on": list(e.depends_on),
                "acts_on": e.acts_on,
                "parameters": e.as_dict(),
            }
            for e in lr.final.effects
        ],
        "recording_consistency": consistency,
        "vehicle_file": vehicle_file,
        "settings": {"dt_s": setup.dt_s, "grid_s": setup.spacing_s},
        "environment": environment(),
    }
    return _round(report), {"baseline": base_p, "final": fin_p}


def _num(x: Any, fmt: str = ".3f") -> str:
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, fmt)


def _structure_lines(st: dict[str, Any] | None, table: dict[str, Any]) -> list[str]:
    """The calibrated file's structure error per output and where each came from."""
    if not st:
        return []
    lines = ["", "## Structure error", ""]
    if st["validation_independent"]:
        lines.append("The posterior says how well the calibration data pin the parameters, not "
                     "how well the model's structure carries beyond them: each output with a "
                     "reference channel in the validation recordings gets its structure error "
                     "from the residual of that channel's lead over the engine-out coolant "
                     "there (95 % upper bounds, the parameters' own part taken out); the rest "
                     "keep the source file's terms.")  # fmt: skip
    else:
        lines.append("No validation recordings given (`--validate`): the held-out tail of a "
                     "calibration recording is no independent evidence, so every output keeps "
                     "the source file's structure terms (conservative).")  # fmt: skip
    lines += ["", "| output | std_K | lead_fraction | from | evidence |", "|---|---|---|---|---|"]
    ev = {e["output"]: e for e in st["evidence"]}
    for out, row in table.get("structure", {}).items():
        e = ev.get(out)
        note = (f"{e['channel']}: rms {e['rms_K']:.2f} K, parameters {e['posterior_K']:.2f} K, "
                f"{e['independent']:.0f} independent samples" if e else "-")  # fmt: skip
        lines.append(f"| {out} | {row['std_K']:.3g} | {row['lead_fraction']:.3g} | "
                     f"{st['whence'].get(out, '-')} | {note} |")  # fmt: skip
    return lines


def write_markdown(path: Path, rep: dict[str, Any]) -> None:
    lines = ["# Calibration report", ""]
    lines += [f"- calibration data: {', '.join(rep['datasets']['calibration'])}",
              f"- validation data: {', '.join(rep['datasets']['validation'])}",
              f"- channels: {', '.join(rep['channels'])}",
              f"- vehicle file written: `{rep['vehicle_file']}`"]  # fmt: skip
    env = rep.get("environment", {})
    if env:
        simd = " ".join(env["numpy_simd_dispatched"]) or "baseline only"
        lines.append(f"- numerics: numpy {env['numpy']} (vector code {simd}), scipy "
                     f"{env['scipy']}, {env['machine']}"
                     + "".join(f", {k}={v}" for k, v in env["kernel_env"].items()))  # fmt: skip
    lines.append("")
    lines += ["## Before and after", "",
              "RMSE / max |error| in K: the vehicle file as given, calibrated without effects "
              "(baseline), calibrated with the effects added (final).", "",
              "| role | channel | file | baseline | final |", "|---|---|---|---|---|"]  # fmt: skip
    for role in ("calibration", "validation"):
        for ch, m in rep["baseline"]["metrics"].get(role, {}).items():
            u = rep["uncalibrated"]["metrics"][role].get(ch, {})
            f = rep["final"]["metrics"][role].get(ch, {})
            cells = [f"{x.get('rmse_K', float('nan')):.2f} / {x.get('max_abs_K', float('nan')):.2f}"
                     for x in (u, m, f)]  # fmt: skip
            lines.append(f"| {role} | {ch} | {' | '.join(cells)} |")
    lines += ["", "Per recording, RMSE / max |error| in K:", "",
              "| role | recording | channel | file | baseline | final |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for role in ("calibration", "validation"):
        for rec, chans in rep["baseline"]["per_recording"][role].items():
            for ch in chans:
                row = [rep[part]["per_recording"][role].get(rec, {}).get(ch, {})
                       for part in ("uncalibrated", "baseline", "final")]  # fmt: skip
                cells = [f"{_num(x.get('rmse_K'), '.2f')} / {_num(x.get('max_abs_K'), '.2f')}"
                         for x in row]  # fmt: skip
                lines.append(f"| {role} | {rec} | {ch} | {' | '.join(cells)} |")
    lines += ["", "Time to 80 °C on validation (measured / model, s):", ""]
    for part in ("uncalibrated", "final"):
        items = [f"{w['recording']} {_num(w['measured_s'], '.0f')}/{_num(w['model_s'], '.0f')}"
                 for w in rep[part]["warm_up_80C"]]  # fmt: skip
        lines.append(f"- {part}: {', '.join(items)}")
    lines += ["", "## Parameters", "",
              "A value at its bound is where the data pushed it, not what they determine: "
              "it may stand in for something the model lacks.", "",
              "| parameter | baseline | final | 1-sigma (final) | bounds | at bound |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    unc = rep["final"]["uncertainty"]
    at = set(rep["final"].get("at_bound", []))
    for k, v in rep["final"]["parameters"].items():
        b = rep["baseline"]["parameters"].get(k)
        bs = f"{b:.4g}" if isinstance(b, float) else "-"
        lo, hi = cp.parameter_bounds(k)
        lines.append(f"| {k} | {bs} | {v:.4g} | {unc.get(k, float('nan')):.2g} | "
                     f"{lo:.4g} ... {hi:.4g} | {'yes' if k in at else ''} |")  # fmt: skip
    lines += ["", "## Suspects (residual of the baseline vs signals)", "",
              "| signal | corr. residual | corr. implied heat flow |", "|---|---|---|"]  # fmt: skip
    for s in rep["suspects"][:10]:
        lines.append(f"| {s['signal']} | {s['correlation']:+.2f} | "
                     f"{s['heat_flow_correlation']:+.2f} |")  # fmt: skip
    lines += ["", "## Effects tested", "",
              "| round | effect | screened cal. RMSE [K] | probed val. RMSE [K] "
              "| validation RMSE [K] | validation score [K] | same, effect off [K] | BIC "
              "| calibration RMSE [K] | same, effect off [K] | BIC on calibration | evidence "
              "| accepted |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for t in rep["effects_tested"]:
        lines.append(f"| {t['round']} | {t['name']} | {_num(t.get('screen_rmse_K'))} | "
                     f"{_num(t.get('probe_rmse_K'))} | {_num(t['validation_rmse_K'])} | "
                     f"{_num(t.get('validation_score_K'))} | {_num(t.get('ablated_score_K'))} | "
                     f"{_num(t['score'], '+.1f')} | {_num(t.get('calibration_rmse_K'))} | "
                     f"{_num(t.get('ablated_calibration_rmse_K'))} | "
                     f"{_num(t.get('calibration_score'), '+.1f')} | {t.get('evidence') or ''} | "
                     f"{'yes' if t['accepted'] else ''} |")  # fmt: skip
    lines += _anchor_lines(rep)
    lines += _consistency_lines(rep.get("recording_consistency"))
    lines += ["", "## Effects added", ""]
    if not rep["effects_added"]:
        lines.append("None: no candidate was significant on validation or calibration data.")
    for e in rep["effects_added"]:
        params = ", ".join(f"{k} = {v:.4g}" for k, v in e["parameters"].items())
        lines.append(f"- **{e['name']}** on {e['acts_on']} (uses {', '.join(e['depends_on'])}):"
                     f" {params}")  # fmt: skip
    lines += ["", "Plots: `measured_vs_model.png`, `residual_vs_suspects.png`"
              + (", `recording_consistency.png`" if _has_scales(rep.get("recording_consistency"))
                 else "")
              + ".", ""]  # fmt: skip
    path.write_text("\n".join(lines), encoding="utf-8")


def _anchor_lines(rep: dict[str, Any]) -> list[str]:
    """The channels' sensors and weights, excluded samples, priors and suspect parameters."""
    lines = ["", "## Channels", "",
             "Each channel's sensor (noise, lag) and how its rows counted in the last joint fit: "
             "the residual it left (sigma) and its independent samples.", "",
             "| channel | node | noise [K] | lag [s] | sigma [K] | independent samples | source |",
             "|---|---|---|---|---|---|---|"]  # fmt: skip
    for ch, s in rep.get("sensors", {}).items():
        lines.append(f"| {ch} | {s['node']} | {_num(s['noise_K'])} | {s['tau_s']:g} | "
                     f"{_num(s.get('sigma_K'))} | {_num(s.get('independent_samples'), '.1f')} | "
                     f"{s['source']} |")  # fmt: skip
    ex = rep.get("reference_exclusions", [])
    lines += ["", "## Reference samples excluded from the fit", ""]
    if not ex:
        lines.append("None: every reference sample passed the checks (gap, implausible, jump, "
                     "stuck, lag).")  # fmt: skip
    else:
        lines += ["| recording | channel | reason | from [s] | to [s] | samples | detail |",
                  "|---|---|---|---|---|---|---|"]  # fmt: skip
        for e in ex:
            lines.append(f"| {e['recording']} | {e['channel']} | {e['reason']} | {e['t0_s']:.0f} "
                         f"| {e['t1_s']:.0f} | {e['samples']} | {e['detail']} |")  # fmt: skip
    lines += ["", "## Priors and posterior", "",
              "Each fitted parameter's prior (the vehicle file's `[uncertainty]`, relative for "
              "multipliers), its posterior and how far the final value lies from the prior "
              "(z, in prior sigmas).", "",
              "| parameter | final | prior sigma | posterior sigma | z | prior source |",
              "|---|---|---|---|---|---|"]  # fmt: skip
    for n, pr in rep.get("priors", {}).items():
        v = rep["final"]["parameters"].get(n)
        lines.append(f"| {n} | {_num(v, '.4g')} | {pr['prior_sigma']:.3g} | "
                     f"{_num(pr['posterior_sigma'], '.3g')} | {pr['z']:+.2f} | "
                     f"{pr['prior_source']} |")  # fmt: skip
    if rep.get("fuel_anchor") is not None:
        lines.append(f"\nThe logged fuel flow gives {rep['fuel_anchor']:.3f} of the maps' fuel "
                     "energy: the heat input's prior is centred there.")  # fmt: skip
    lines += _structure_lines(rep.get("structure"), rep.get("posterior_uncertainty", {}))
    lines += ["", "## Suspect parameters", ""]
    found = rep.get("findings", [])
    if not found:
        lines.append(f"None: every fitted parameter lies within {3:g} prior sigmas and inside "
                     "its bounds.")  # fmt: skip
    for f in found:
        where = "at its bound" if f["at_bound"] else ""
        if f["z"] is not None:
            where = f"{f['z']:+.1f} prior sigmas" + (", at its bound" if f["at_bound"] else "")
        lines.append(f"- **{f['parameter']} = {f['value']:.4g}** ({where}): {f['meaning']}. "
                     "Not a calibrated value: the file keeps its prior width.")  # fmt: skip
    bal = rep.get("energy_balance", [])
    if bal:
        lines += ["", "## Energy balance (calibration, final model)", "",
                  "| recording | fuel, maps [MJ] | fuel, logged [MJ] | brake [MJ] "
                  "| wall heat [MJ] | brake efficiency | wall-heat share |",
                  "|---|---|---|---|---|---|---|"]  # fmt: skip
        for b in bal:
            lines.append(f"| {b['recording']} | {b['fuel_maps_MJ']:.2f} | "
                         f"{_num(b['fuel_logged_MJ'], '.2f')} | {b['brake_MJ']:.2f} | "
                         f"{b['wall_heat_MJ']:.2f} | {_num(b['brake_efficiency'])} | "
                         f"{_num(b['wall_heat_share'])} |")  # fmt: skip
    return lines


def _has_scales(c: dict[str, Any] | None) -> bool:
    """A consistency check with at least one refitted recording: something to plot."""
    return c is not None and any(r["scale"] is not None for r in c["recordings"])


def _consistency_lines(c: dict[str, Any] | None) -> list[str]:
    if not c:
        return []
    lines = ["", "## Do the recordings agree?", "",
             "Each recording's own heat-input scale, refitted on its warm-up with everything else "
             "as calibrated (1: the calibrated model's heat), and the final model's RMSE / max "
             "|error| on it [K] and the error of its time to 80 °C [s] with the calibrated "
             "and with its own scale.", "",
             "| recording | own scale | 1-sigma | calibrated | own scale | 80 °C: calibrated "
             "| own scale | stands out |",
             "|---|---|---|---|---|---|---|---|"]  # fmt: skip
    for r in c["recordings"]:
        lines.append(f"| {r['recording']} | {_num(r['scale'])} | {_num(r['sigma'])} | "
                     f"{_num(r['rmse_K'], '.2f')} / {_num(r['max_abs_K'], '.2f')} | "
                     f"{_num(r['own_rmse_K'], '.2f')} / {_num(r['own_max_abs_K'], '.2f')} | "
                     f"{_num(r.get('warm_up_error_s'), '+.0f')} | "
                     f"{_num(r.get('own_warm_up_error_s'), '+.0f')} | "
                     f"{'yes' if r['stands_out'] else ''} |")  # fmt: skip
    if c["median"] is not None:
        verdict = ("they disagree: no parameter set fits every one, they differ in something "
                   "the logged inputs do not carry" if c["disagree"] else "they agree")  # fmt: skip
        lines += ["", f"Judged {c['judged']} warm-ups (three or more name the one that stands "
                  f"out): median {c['median']:.3f}, scatter {c['chi2_reduced']:.1f} sigma² "
                  f"(the sigma counts noise, not the model's structure): {verdict}."]  # fmt: skip
    else:
        lines += ["", "Fewer than two recordings with a warm-up: nothing to compare."]
    return lines


def plot_measured_vs_model(path: Path, preds: dict[str, dict[str, list[ft.Prediction]]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = [("calibration", p) for p in preds["baseline"]["calibration"]] + [
        ("validation", p) for p in preds["baseline"]["validation"]
    ]
    finals = preds["final"]["calibration"] + preds["final"]["validation"]
    fig, axes = plt.subplots(len(runs), 1, figsize=(11, 3.2 * len(runs)), squeeze=False)
    for ax, (role, p), pf in zip(axes[:, 0], runs, finals, strict=True):
        t = p.recording.trace.time_s - p.recording.trace.time_s[0]
        for ch, m in p.recording.measured_K.items():
            ax.plot(t, m - ZERO_DEGC_K, "k.", ms=1.5, label=f"measured {ch}")
            ax.plot(t, p.model_K[ch] - ZERO_DEGC_K, "b-", lw=1, label="model before")
            ax.plot(t, pf.model_K[ch] - ZERO_DEGC_K, "r-", lw=1, label="model after")
        ax.set_title(f"{role}: {p.recording.name}", fontsize=9)
        ax.set_ylabel("[°C]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_residual_vs_suspects(
    path: Path, series: dict[str, np.ndarray], suspects: Sequence[str]
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [s for s in suspects if s in series][:4]
    fig, axes = plt.subplots(1, max(len(names), 1), figsize=(4 * max(len(names), 1), 3.5),
                             squeeze=False)  # fmt: skip
    for ax, name in zip(axes[0], names, strict=False):
        ax.plot(series[name], series["residual_K"], ".", ms=2, alpha=0.5)
        ax.set_xlabel(name, fontsize=8)
        ax.set_ylabel("residual model - measured [K]", fontsize=8)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_consistency(path: Path, c: dict[str, Any]) -> None:
    """Each recording's own warm-up heat with its 1-sigma, the median and its 10 % band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in c["recordings"] if r["scale"] is not None]
    fig, ax = plt.subplots(figsize=(max(5.0, 0.9 * len(rows) + 2.0), 3.8))
    x = np.arange(len(rows))
    colour = ["tab:red" if r["stands_out"] else "tab:blue" for r in rows]
    ax.errorbar(x, [r["scale"] for r in rows], yerr=[r["sigma"] or 0.0 for r in rows],
                fmt="none", ecolor="0.4", capsize=3)  # fmt: skip
    ax.scatter(x, [r["scale"] for r in rows], c=colour, zorder=3)
    if c["median"] is not None:
        m = c["median"]
        ax.axhline(m, color="k", lw=1, label=f"median {m:.3f}")
        d = c["min_deviation"]
        ax.axhspan(m * (1 - d), m * (1 + d), color="0.85", label=f"{d:.0%} of the median")
        ax.legend(fontsize=7)
    ax.set_xticks(x, [r["recording"] for r in rows], rotation=30, ha="right", fontsize=7)
    ax.set_ylabel("own heat-input scale / calibrated", fontsize=8)
    ax.set_title("warm-up heat each recording asks for (red: stands out)", fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_all(out_dir: Path, rep: dict[str, Any], preds: Any, series: Any) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "report.json").write_text(json.dumps(rep, indent=2) + "\n", encoding="utf-8")
    write_markdown(out_dir / "report.md", rep)
    plot_measured_vs_model(out_dir / "measured_vs_model.png", preds)
    plot_residual_vs_suspects(
        out_dir / "residual_vs_suspects.png", series, [s["signal"] for s in rep["suspects"]]
    )
    if _has_scales(rep.get("recording_consistency")):
        plot_consistency(out_dir / "recording_consistency.png", rep["recording_consistency"])
