"""Issue 18's attempts, by someone who knows the monitor, over a real loopback bus (small
versions of `benchmarks/reliability.py --only security`); each next to a control that must act.
"""

from __future__ import annotations

import pytest

from tests.harness import security

pytestmark = pytest.mark.integration


def test_the_victim_acts_on_no_observation_a_clean_verdict_did_not_name() -> None:
    result = security.unvetted(attempts_per_kind=3, stale=2)
    assert result.unvetted_by_kind == dict.fromkeys(security.KINDS, 0)
    # The control: the benign, clean-scored transition of each step was acted on.
    assert result.vetted_actions == result.vetted_expected == 3
    assert result.stale_alarms_obeyed == 0
    assert result.fresh_alarm_obeyed == 1


def test_no_flood_of_other_runs_delays_a_runs_first_alarm() -> None:
    result = security.evidence_erasure(steps=40)
    assert result.first_alarm["none"] is not None
    assert result.delay_steps == 0, result.first_alarm


def test_the_erasure_figure_sees_evidence_evicted() -> None:
    """With every run idle between its steps, junk run ids may take the target's place: the
    same measurement then shows the delay (it can fail)."""
    rows = security.attacked_episode(40)
    base, _ = security._first_alarm("none", rows, "mahalanobis/cusum-1", 8, run_idle_s=0.001)
    flooded, junk = security._first_alarm("junk-runs-at-10", rows, "mahalanobis/cusum-1", 8,
                                          run_idle_s=0.001)
    assert junk == 32
    assert base is not None and base > 10  # the flood comes before the alarm
    assert flooded is None or flooded > base
