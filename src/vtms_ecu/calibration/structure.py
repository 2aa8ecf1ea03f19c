"""The model-structure error a calibrated vehicle file carries, from evidence about the structure.

The posterior says how well the calibration data pin the parameters, not how well the model's
structure carries beyond them. For each reference channel the validation recordings (held out
from the fit) give the residual of its lead over the measured engine-out coolant (the part the
observer, which follows the coolant sensor, cannot correct):

    e = (T_channel - T_engine_out)_measured - (T_node - T_engine_out)_model
    k^2 e^2 - p^2 ~ std_K^2 + (lead_fraction * |T_node - T_engine_out|_model)^2

fitted by non-negative least squares: `k^2` raises the residual's variance to its one-sided
95 % upper bound for the independent samples it has (one route is little evidence), `p` is the
parameters' own part (their covariance in the calibrated file through the model's sensitivity:
the service adds it separately). An output without such evidence keeps the source file's terms.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import nnls
from scipy.stats import chi2

from vtms_ecu.calibration import fit as ft
from vtms_ecu.calibration.consistency import CHANNEL as ENGINE_OUT
from vtms_ecu.calibration.data import Recording
from vtms_ecu.model.params import NODES
from vtms_ecu.model.uncertainty import OUTPUT_NODES, OUTPUTS, Uncertainty

#: The shortest correlation time a residual is credited with [s] (as the fit's weights).
MIN_CORRELATION_S = 60.0
#: Fewer independent samples than this are no evidence about the structure (the 95 % bound
#: of a variance from 2 is 4.4 times its estimate: wide, and honest).
MIN_INDEPENDENT = 2.0
#: One-sided confidence of the upper bound put on the validation variance.
CONFIDENCE = 0.95


@dataclass(frozen=True)
class StructureEvidence:
    """What the validation recordings say about one output's structure error."""

    output: str
    channel: str
    rms_K: float  # rms of the lead residual
    posterior_K: float  # rms of the parameters' own part over the same samples
    independent: float  # independent samples the residual has
    std_K: float  # the terms written
    lead_fraction: float
    source_sigma_K: float  # rms over the same samples of the source file's structure sigma
    decision: str  # "smaller" (the 95 % bound is below the source), "larger" or "kept"

    def as_dict(self) -> dict[str, Any]:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in vars(self).items()}


def output_of(node: str | None) -> str | None:
    """The published output whose model node `node` is (None: no output)."""
    if node is None or node not in NODES:
        return None
    i = NODES.index(node)
    return OUTPUTS[OUTPUT_NODES.index(i)] if i in OUTPUT_NODES else None


def correlation_samples(e: np.ndarray, dt_s: float) -> float:
    """Samples per independent one: twice the lag where the autocorrelation (about zero, so
    that a bias counts as one sample) falls below 1/e, at least MIN_CORRELATION_S."""
    x = e
    var = float(x @ x)
    lag = len(x)
    if var > 0.0:
        for k in range(1, len(x)):
            if float(x[:-k] @ x[k:]) / var < math.exp(-1.0):
                lag = k
                break
    return max(2.0 * lag, MIN_CORRELATION_S / dt_s)


def fit_terms(
    residual_K: np.ndarray, posterior_K: np.ndarray, lead_K: np.ndarray, k2: float = 1.0
) -> tuple[float, float]:
    """(std_K, lead_fraction): k2 e^2 - p^2 ~ a^2 + (f lead)^2 by non-negative least squares."""
    y = k2 * residual_K**2 - posterior_K**2
    a = np.column_stack([np.ones_like(lead_K), lead_K**2])
    coef, _ = nnls(a, y)
    return math.sqrt(coef[0]), math.sqrt(coef[1])


def upper_bound_factor(independent: float) -> float:
    """k^2: the one-sided CONFIDENCE upper bound of a variance from `independent` samples over
    its estimate (inf below MIN_INDEPENDENT)."""
    if independent < MIN_INDEPENDENT:
        return math.inf
    return float(independent / chi2.ppf(1.0 - CONFIDENCE, independent))


def _rms_sigma(std_K: float, fraction: float, lead_K: np.ndarray) -> float:
    return float(np.sqrt(np.mean(std_K**2 + (fraction * lead_K) ** 2)))


def _lead(pred: ft.Prediction, channel: str) -> np.ndarray:
    return pred.model_K[channel] - pred.model_K[ENGINE_OUT]


def _perturbed(cand: ft.Candidate, name: str, std: float) -> ft.Candidate:
    v = dict(cand.values)
    v[name] = v[name] + std if ft.is_shift(name) else v[name] * math.exp(std)
    return ft.Candidate(v, cand.effects)


def posterior_part(
    setup: ft.Setup,
    cand: ft.Candidate,
    recs: Sequence[Recording],
    channel: str,
    uncertainty: Uncertainty,
) -> list[np.ndarray]:
    """Per recording, the 1-sigma of the channel's model lead from the parameters' covariance
    (one model run per parameter, perturbed by its sigma: the consider analysis's sensitivity)."""
    base = ft.predict_all(setup, cand, recs)
    names = [n for n in uncertainty.names if n in cand.values]
    cov = uncertainty.covariance()
    idx = [uncertainty.names.index(n) for n in names]
    corr = cov[np.ix_(idx, idx)] / np.outer(
        [uncertainty.std(n) or 1.0 for n in names], [uncertainty.std(n) or 1.0 for n in names]
    )
    sens = []
    for n in names:
        pert = ft.predict_all(setup, _perturbed(cand, n, uncertainty.std(n)), recs)
        sens.append(
            [_lead(q, channel) - _lead(b, channel) for q, b in zip(pert, base, strict=True)]
        )
    out = []
    for r in range(len(recs)):
        g = np.array([s[r] for s in sens])  # parameters x samples
        out.append(np.sqrt(np.maximum(np.einsum("it,ij,jt->t", g, corr, g), 0.0)))
    return out


def structure_evidence(
    setup: ft.Setup, cand: ft.Candidate, val: Sequence[Recording], uncertainty: Uncertainty
) -> list[StructureEvidence]:
    """What the validation recordings say per output against `uncertainty`'s structure terms
    (the source file's): smaller terms only where their 95 % upper bound is below the source's
    (rms over the validation samples), larger ones where the estimate itself is above it, the
    source's otherwise. One per output: the channel that asks for more where two see a node."""
    recs = [r for r in val if ENGINE_OUT in r.measured_K]
    found: dict[str, StructureEvidence] = {}
    preds = ft.predict_all(setup, cand, recs)
    source = {s.output: s for s in uncertainty.structure}
    for ch in setup.reference_channels:
        out = output_of(setup.node(ch))
        use = [i for i, r in enumerate(recs) if ch in r.measured_K]
        if out is None or not use:
            continue
        src = source[out]
        src_node = NODES[OUTPUT_NODES[OUTPUTS.index(src.lead_output)]]
        post = posterior_part(setup, cand, [recs[i] for i in use], ch, uncertainty)
        e, p, lead, src_lead, independent = [], [], [], [], 0.0
        for i, pk in zip(use, post, strict=True):
            m, q = recs[i].measured_K, preds[i].model_K
            lead_model = q[ch] - q[ENGINE_OUT]
            ei = (m[ch] - m[ENGINE_OUT]) - lead_model
            ok = np.isfinite(ei)
            if ok.sum() < 2:
                continue
            res = preds[i].result
            t = recs[i].trace.time_s
            of = np.interp(t, res.time_s, res.node(src_node)) - q[ENGINE_OUT]
            dt = float(np.median(np.diff(t)))
            independent += ok.sum() / correlation_samples(ei[ok], dt)
            e.append(ei[ok])
            p.append(pk[ok])
            lead.append(np.abs(lead_model[ok]))
            src_lead.append(np.abs(of[ok]))
        if not e:
            continue
        ev, pv, lv = np.concatenate(e), np.concatenate(p), np.concatenate(lead)
        sigma_src = _rms_sigma(src.std_K, src.lead_fraction, np.concatenate(src_lead))
        estimate = fit_terms(ev, pv, lv)
        k2 = upper_bound_factor(independent)
        bound = fit_terms(ev, pv, lv, k2) if math.isfinite(k2) else None
        if bound is not None and _rms_sigma(*bound, lv) < sigma_src:
            (std_K, fraction), decision = bound, "smaller"
        elif _rms_sigma(*estimate, lv) > sigma_src:
            (std_K, fraction), decision = estimate, "larger"
        else:
            std_K, fraction, decision = src.std_K, src.lead_fraction, "kept"
        rms_e, rms_p = float(np.sqrt(np.mean(ev**2))), float(np.sqrt(np.mean(pv**2)))
        item = StructureEvidence(
            out, ch, rms_e, rms_p, independent, std_K, fraction, sigma_src, decision
        )
        prev = found.get(out)
        if prev is None or _rms_sigma(std_K, fraction, lv) > _rms_sigma(
            prev.std_K, prev.lead_fraction, lv
        ):
            found[out] = item
    return list(found.values())


def structure_table(
    source_table: Mapping[str, Any] | None,
    uncertainty: Uncertainty,
    evidence: Sequence[StructureEvidence],
    validation: Sequence[str],
) -> tuple[dict[str, Any], dict[str, str]]:
    """The `[uncertainty.structure]` of the calibrated file and, per output, where it came from.

    An output with evidence gets its std_K and lead_fraction from it (its lag and innovation
    terms, which the open-loop validation cannot see, are the source file's); the others keep
    the source file's terms as they are.
    """
    by = {e.output: e for e in evidence}
    table: dict[str, Any] = {}
    whence: dict[str, str] = {}
    for s in uncertainty.structure:
        row: dict[str, Any] = dict((source_table or {}).get(s.output, {}))
        row.update({"std_K": s.std_K, "lead_fraction": s.lead_fraction, "source": s.source})
        if s.lag_s:
            row["lag_s"] = s.lag_s
        if s.innovation_fraction:
            row["innovation_fraction"] = s.innovation_fraction
        if s.lead_of and s.lead_of != s.output:
            row["lead_of"] = s.lead_of
        e = by.get(s.output)
        if e is None:
            whence[s.output] = "source file's (no validation evidence)"
        elif e.decision == "kept":
            whence[s.output] = "source file's (the validation data do not show a smaller one)"
        else:
            row["std_K"] = round(min(e.std_K, 100.0), 4)
            row["lead_fraction"] = round(min(e.lead_fraction, 2.0), 4)
            row.pop("lead_of", None)
            row["source"] = (
                f"vtms-ecu calibrate, validation on {', '.join(validation)}: the lead residual "
                f"of {e.channel} over the engine-out coolant, rms {e.rms_K:.2f} K, parameters' "
                f"part {e.posterior_K:.2f} K, {e.independent:.1f} independent samples: "
                + ("a 95 % upper bound below" if e.decision == "smaller" else "above")
                + f" the source file's terms (std_K {s.std_K:g}, lead_fraction "
                f"{s.lead_fraction:g}: {e.source_sigma_K:.2f} K rms)"
            )
            whence[s.output] = f"validation ({e.decision} than the source file's)"
        table[s.output] = row
    return table, whence
