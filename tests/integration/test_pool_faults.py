"""A monitor pool behind a mesh of two routers, all real processes, under kill -9.

Each test runs `tests.harness.pool_faults.pool_faults` (2 routers, 2 pooled monitors, 8 guarded
agents half on each router) with one fault, and asserts what issue 22 asks: the run's owner
seen gone within the lease and one step, no verdict lost, none doubled, every statistic that of
an unbroken stream, no one-step junk episode, nothing an agent gave up on scored as live.
The figures of `benchmarks/reliability.py` come from the same scenario, with both faults.
"""

from __future__ import annotations

import pytest

from rlguard.services.settings import BusSettings
from tests.harness.pool_faults import pool_faults

pytestmark = [pytest.mark.integration, pytest.mark.chaos]
#: One step of a run, with room for a loaded 2-core machine.
STEP_BUDGET_MS = 200.0


def test_a_killed_then_restarted_member_loses_and_doubles_nothing() -> None:
    result = pool_faults(faults=("monitor",), after_fault_s=1.5)
    assert result.moved_runs > 0  # the killed member owned runs: the check can fail
    assert result.kill_suspend_ms <= BusSettings().lease_ms + STEP_BUDGET_MS
    assert result.kill_lost_verdicts == 0
    assert result.duplicate_scores == 0
    assert result.statistic_mismatch_steps == 0
    assert result.verdicts > 8 * 90  # every agent went on through both changes


def test_a_killed_then_restarted_router_leaves_no_junk_and_nothing_stale() -> None:
    result = pool_faults(faults=("router",))
    assert result.router_outage_ms > 2000  # longer than the agents' score timeout
    assert result.router_kill_junk_episodes == 0
    assert result.heal_stale_scored == 0
    # at the break, at most the one step each agent had in flight reached a member
    assert result.break_in_flight_scored <= result.runs
    assert result.duplicate_scores == 0
    assert result.statistic_mismatch_steps == 0
