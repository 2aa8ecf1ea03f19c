"""The soak in short: an hour of clock time dense with events (the full 24 h is
`vtms-ecu bench soak --hours 24`).

Why an hour catches growth: it compares the live Python objects after the first quarter hour
with those at the end, after dozens of process starts, crashes, bus-offs and key-offs and some
twenty thousand ticks. Anything kept per tick (one float in a list is one object) adds over ten
thousand objects between the two samples, several per cent of the ~10^5 the process holds; a
leak per start, crash or bus-off adds its size times some twenty events. What grows a list that
every tick walks shows up there first, before it shows in the time per tick.
"""

from __future__ import annotations

import pytest

from vtms_ecu.canio.dbc import load_database
from vtms_ecu.service.soak import make_schedule, run_soak
from vtms_ecu.vehicle import load_vehicle

#: The samples are taken after a full garbage collection; what varies between two of them
#: without a leak is the interpreter's own caches (a few hundred objects).
OBJECT_GROWTH_MAX = 0.01
#: Resident memory: the allocator keeps freed arenas, so a little growth is no leak.
RSS_GROWTH_MAX_MB = 3.0


@pytest.mark.slow
def test_an_hour_of_starts_crashes_bus_offs_and_key_offs(tmp_path) -> None:
    schedule = make_schedule(
        1.0, seed=3, drive_s=(240.0, 600.0), off_s=(300.0, 900.0), events_per_hour=8.0
    )
    result = run_soak(
        load_database(), load_vehicle(), 1.0, tmp_path, schedule=schedule, sample_s=900.0
    )
    assert result.failures == {}, result.examples
    # The schedule did what it says: every kind of event, many times.
    assert result.drives >= 4 and result.key_offs >= 3
    assert result.crashes >= 3 and result.bus_offs >= 3
    assert result.saves > 100 and result.last_sequence >= result.saves
    # Qualifiers honest and yet useful: most of the published statuses are valid.
    assert result.valid_share > 0.5
    first, last = result.hours[0], result.hours[-1]
    assert last.hour >= 0.9
    growth = (last.live_objects - first.live_objects) / first.live_objects
    assert growth <= OBJECT_GROWTH_MAX, (first, last)
    assert last.rss_MB - first.rss_MB <= RSS_GROWTH_MAX_MB, (first, last)
