"""The fuzz suite's budget: a fixed, derandomised profile in CI, a long one on request.

``VTMS_FUZZ=long pytest tests/fuzz`` runs 50 times the examples with fresh random draws; plain
``pytest`` runs the same examples every time, within a budget of 60 s (tests/fuzz took 31 s on
the shared 2-core box: ``pytest tests/fuzz -p no:cacheprovider``).
"""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

LONG = os.environ.get("VTMS_FUZZ") == "long"


def fuzz(examples: int) -> settings:
    """Settings for one fuzz test with ``examples`` examples in CI."""
    return settings(
        max_examples=examples * 50 if LONG else examples,
        derandomize=not LONG,
        deadline=None,  # the shared machine's pauses are not the reader's
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
        database=None,
    )
