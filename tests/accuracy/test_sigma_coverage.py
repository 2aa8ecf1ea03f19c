"""The published sigma is honest on a plant that is not the model: a few simulated minutes of
stop-start driving (with engine-off phases) from the independent test plant (vtms_ecu.sim),
replayed through the service core, scored against the plant's truth as `vtms-ecu accuracy`
scores it. No number of the sigma was set on this route (docs/sigma.md names the tuning
routes)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vtms_ecu.accuracy.evaluate import OUTPUTS, evaluate_table
from vtms_ecu.canio.dbc import load_database
from vtms_ecu.service.core import ServiceCore
from vtms_ecu.sim import ROUTES, run_route
from vtms_ecu.vehicle import load_vehicle


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    vehicle = load_vehicle()
    route = ROUTES["urban"](15.0)
    route = dataclasses.replace(route, name="short", speed_kmh=route.speed_kmh[:480])  # 8 min
    table, _truth = run_route(vehicle, route, dt_s=0.5).write(tmp_path_factory.mktemp("p"), "r")
    result = evaluate_table(table, ServiceCore(load_database(), vehicle))
    assert result is not None
    return {s["output"]: s for s in result.summary["scores"] if s["against"] == "truth"}


@pytest.mark.parametrize("output", OUTPUTS)
def test_truth_within_two_sigma_on_the_ticks_published_valid_or_degraded(scored, output):
    rows = scored[output]["phases"]["all"]
    n0, n1 = rows["0"]["n"], rows["1"]["n"]
    assert n0 + n1 > 2000  # most of the 8 minutes are judged (qualifier 0 or 1)
    within = (rows["0"]["within_2sigma"] or 0.0) * n0 + (rows["1"]["within_2sigma"] or 0.0) * n1
    # The target of the published sigma: >= 90 % within 2 sigma (a Gaussian 95 %; the model's
    # structure error is a bias, not noise, so less margin is honest).
    assert within / (n0 + n1) >= 0.90, rows


@pytest.mark.parametrize("output", OUTPUTS)
def test_valid_ticks_beyond_three_sigma_at_most_one_percent(scored, output):
    beyond = scored[output]["valid_beyond_3sigma"]
    assert beyond is None or beyond <= 0.01  # the target: a Valid value has earned it


def test_the_sigma_is_useful_where_the_model_is_good(scored):
    # The engine-out coolant, held by its sensor, is published Valid most of the time.
    rows = scored["CoolantTempEngineOutModel"]["phases"]["all"]
    assert rows["0"]["n"] > 0.5 * (rows["0"]["n"] + rows["1"]["n"])
    assert np.isfinite(rows["0"]["rmse_K"])
