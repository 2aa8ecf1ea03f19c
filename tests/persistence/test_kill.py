"""kill -9 of the real daemon at random moments: the state file always loads, never stale.

The full series (200 kills) is `vtms-ecu bench persistence`; this is its short form for CI.
"""

from __future__ import annotations

import pytest

from vtms_ecu.persistence.bench import judge, kill_runs

SAVE_PERIOD_S = 0.2  # frequent saves, so that many kills land between and during writes


@pytest.mark.slow
def test_sigkill_never_leaves_a_bad_or_stale_file(tmp_path):
    kills = kill_runs(20, tmp_path, save_period_s=SAVE_PERIOD_S, parallel=4, seed=6)
    figures = judge(kills, SAVE_PERIOD_S)
    assert figures["kills"] == 20
    assert [k for k in kills if k.status != "ok"] == []
    # Saves are made on the 100 ms ticks, early enough that the background write ends before
    # the file on disk is one period old: at a kill it is never older than that, as long as
    # the machine lets the loop keep its deadlines; a daemon that is not
    # scheduled computes nothing new either (`stale_files` counts those too: a figure).
    assert figures["stale_files_punctual"] == 0, [(k.age_s, k.loop_late) for k in kills]
    # Most kills hit a daemon that was saving (the others hit its start): the check above
    # was exercised.
    assert figures["kills_after_a_save_of_the_run"] >= 10
