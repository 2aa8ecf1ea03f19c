"""The structure-term fit (vtms_ecu.accuracy.structure): it finds a known term in synthetic
records, and the parts it records from a replay re-combine to the sigma the service published."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vtms_ecu.accuracy.structure import (
    SIGNALS,
    Criteria,
    Grid,
    RouteRecord,
    Terms,
    combine,
    fit_output,
    record_table,
    score_route,
)
from vtms_ecu.canio.dbc import load_database
from vtms_ecu.model.uncertainty import OUTPUTS
from vtms_ecu.sim import ROUTES, run_route
from vtms_ecu.vehicle import load_vehicle

VB = OUTPUTS.index("valve_bridge")


def _synthetic(name: str, seed: int, n: int = 20000, lead_fraction: float = 0.1) -> RouteRecord:
    """Valve-bridge errors that are Gaussian with sigma = lead_fraction * lead (the observer's
    variance 1 K^2 and nothing else), the lead spread over 0-150 K; every tick Valid by mode."""
    rng = np.random.default_rng(seed)
    lead = rng.uniform(0.0, 150.0, n)
    err = np.zeros((n, 4))
    err[:, VB] = rng.standard_normal(n) * np.hypot(1.0, lead_fraction * lead)
    zeros = np.zeros((n, 4))
    leads = zeros.copy()
    leads[:, VB] = lead
    return RouteRecord(
        name,
        err,
        np.zeros((n, 4), dtype=np.int64),
        np.ones((n, 4)),
        leads,
        zeros,
        np.zeros(n),
        np.zeros(n),
    )


GRID = Grid(
    std_K=(0.0, 1.0, 3.0),
    lead_fraction=(0.0, 0.025, 0.05, 0.075, 0.1, 0.125, 0.15, 0.2),
    lag_s=(0.0, 10.0),
    innovation_fraction=(0.0, 1.0),
)


def test_the_fit_finds_the_lead_fraction_that_made_the_errors():
    records = [_synthetic("a", 1), _synthetic("b", 2)]
    fit = fit_output(records, VB, limit_K=10.0, grid=GRID, criteria=Criteria(0.93, 0.005))
    assert fit.terms is not None
    # 0.075 covers ~|z| <= 1.5 (87 %) of Gaussian errors of 0.1 * lead: fails 93 %; 0.1
    # covers 95.4 %; a larger fraction or any extra term only widens sigma, costing Valid ticks.
    assert fit.terms == Terms(0.0, 0.1, 0.0, 0.0)
    for s in fit.scores.values():
        assert s.within_2sigma == pytest.approx(0.954, abs=0.01)  # 2-sigma share of a Gaussian


def test_a_fit_that_nothing_meets_says_so():
    records = [_synthetic("a", 1, lead_fraction=0.5)]  # beyond the grid's largest fraction
    fit = fit_output(records, VB, limit_K=10.0, grid=GRID, criteria=Criteria(0.93, 0.005))
    assert fit.terms is None and fit.candidates == 0


def test_the_sigma_rule_is_re_applied_per_grid_point():
    record = _synthetic("a", 3)
    narrow = score_route(record, VB, Terms(lead_fraction=0.05), limit_K=10.0)
    wide = score_route(record, VB, Terms(lead_fraction=0.2), limit_K=10.0)
    # sigma <= 10 K: lead <= ~199 K at 0.05 (all ticks), <= ~50 K at 0.2 (a third of them)
    assert narrow.valid == len(record.error_K)
    assert wide.valid == pytest.approx(len(record.error_K) / 3, rel=0.05)


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    vehicle = load_vehicle()
    route = ROUTES["urban"](25.0)
    route = dataclasses.replace(route, name="short", speed_kmh=route.speed_kmh[:240])  # 4 min
    table, _truth = run_route(vehicle, route, dt_s=0.5).write(tmp_path_factory.mktemp("p"), "r")
    from vtms_ecu.accuracy.evaluate import evaluate_table
    from vtms_ecu.service.core import ServiceCore

    published = evaluate_table(table, ServiceCore(load_database(), vehicle))
    return vehicle, record_table(table, load_database(), vehicle), published


def test_the_recorded_parts_recombine_to_the_published_sigma(replayed):
    vehicle, record, published = replayed
    series = {s.output: s for s in published.series}
    by_name = {s.output: s for s in vehicle.uncertainty.structure}
    for i, name in enumerate(OUTPUTS):
        s = by_name[name]
        terms = Terms(s.std_K, s.lead_fraction, s.lag_s, s.innovation_fraction)
        sigma = combine(record, i, terms)
        sent = series[SIGNALS[i]].sigma
        both = np.isfinite(sent) & np.isfinite(sigma)
        assert both.sum() > 0.9 * len(sent)
        # the DBC's resolution is 0.1 K: the published sigma is rounded to it
        np.testing.assert_allclose(sigma[both], sent[both], atol=0.051)
        # and with the file's limit the re-applied rule gives the published qualifiers
        base = record.base_qualifier[:, i]
        qual = np.where((base == 0) & ~(sigma <= vehicle.uncertainty.limits_K[name]), 1, base)
        agree = np.mean(qual[both] == series[SIGNALS[i]].qualifier[both])
        assert agree > 0.995, name  # a sigma within 0.05 K of its limit may round either way


def test_a_saved_record_fits_as_the_replayed_one(tmp_path):
    record = _synthetic("route", 4)
    record.save(tmp_path / "route.sigma_parts.npz")
    loaded = RouteRecord.load(tmp_path / "route.sigma_parts.npz")
    assert loaded.name == "route"
    fits = [fit_output([r], VB, 10.0, GRID) for r in (record, loaded)]
    assert fits[0] == fits[1]
