"""The vehicle file's [uncertainty] section: priors with their sources, correlation, limits."""

from __future__ import annotations

import copy
import sys

import numpy as np
import pytest

from vtms_ecu.errors import ConfigError
from vtms_ecu.model.adjust import PARAMETERS
from vtms_ecu.model.uncertainty import DEFAULT_LIMITS_K, DEFAULT_PRIORS, Uncertainty
from vtms_ecu.vehicle import reference_vehicle_path, vehicle_from_mapping

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib


@pytest.fixture(scope="module")
def reference_mapping() -> dict:
    return tomllib.loads(reference_vehicle_path().read_text(encoding="utf-8"))


def _with(mapping: dict, section: object) -> dict:
    data = copy.deepcopy(mapping)
    if section is None:
        data.pop("uncertainty", None)
    else:
        data["uncertainty"] = section
    return data


def test_reference_vehicle_states_a_sourced_prior_for_every_parameter(reference_mapping):
    u = vehicle_from_mapping(reference_mapping).uncertainty
    assert u.names == tuple(p.name for p in PARAMETERS)
    stated = reference_mapping["uncertainty"]["parameters"]
    for prior in u.priors:
        assert prior.std == stated[prior.name]["std"]
        assert prior.source == stated[prior.name]["source"]
    cov = u.covariance()
    assert cov.shape == (len(PARAMETERS),) * 2
    np.testing.assert_array_equal(np.diag(cov), [p.std**2 for p in u.priors])


def test_a_file_without_the_section_gets_the_defaults(reference_mapping):
    u = vehicle_from_mapping(_with(reference_mapping, None)).uncertainty
    assert {p.name: p.std for p in u.priors} == dict(DEFAULT_PRIORS)
    assert dict(u.limits_K) == dict(DEFAULT_LIMITS_K)
    assert u == Uncertainty.default()


def test_correlation_is_placed_by_name_and_kept_symmetric(reference_mapping):
    section = {
        "parameters": {"htc_coolant": {"std": 0.2, "source": "bench"}},
        "correlation": {
            "names": ["radiator_ua", "heat_input_scale"],
            "matrix": [[1.0, -0.5], [-0.5, 1.0]],
        },
        "limits_K": {"valve_bridge": 6.0},
    }
    u = vehicle_from_mapping(_with(reference_mapping, section)).uncertainty
    i, j = u.names.index("heat_input_scale"), u.names.index("radiator_ua")
    cov = u.covariance()
    expected = -0.5 * u.std("heat_input_scale") * u.std("radiator_ua")
    assert cov[i, j] == pytest.approx(expected) and cov[j, i] == pytest.approx(expected)
    assert u.std("htc_coolant") == 0.2
    assert u.limits_K["valve_bridge"] == 6.0
    assert u.limits_K["oil"] == DEFAULT_LIMITS_K["oil"]


@pytest.mark.parametrize(
    ("section", "message"),
    [
        (
            {"parameters": {"no_such": {"std": 0.1, "source": "x"}}},
            "uncertainty.parameters.no_such",
        ),
        ({"parameters": {"htc_oil": {"std": -0.1, "source": "x"}}}, "htc_oil.std"),
        ({"parameters": {"htc_oil": {"std": 0.1}}}, "htc_oil.source: missing"),
        ({"limits_K": {"valve_bridge": 0.0}}, "limits_K.valve_bridge"),
        ({"limits_K": {"exhaust": 3.0}}, "limits_K.exhaust"),
        ({"correlation": {"names": ["htc_oil", "nope"], "matrix": [[1, 0], [0, 1]]}}, "'nope'"),
        (
            {"correlation": {"names": ["htc_oil", "htc_coolant"], "matrix": [[1, 0.3], [0.2, 1]]}},
            "symmetric",
        ),
        (
            {
                "correlation": {
                    "names": ["htc_oil", "htc_coolant", "radiator_ua"],
                    "matrix": [[1, 0.9, -0.9], [0.9, 1, 0.9], [-0.9, 0.9, 1]],
                }
            },
            "positive semi-definite",
        ),
        ({"covariance": {}}, "uncertainty.covariance"),
    ],
)
def test_a_wrong_section_names_its_key(reference_mapping, section, message):
    with pytest.raises(ConfigError, match=message.replace(".", r"\.").replace("(", r"\(")):
        vehicle_from_mapping(_with(reference_mapping, section))
