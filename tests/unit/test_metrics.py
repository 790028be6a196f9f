"""The monitor's per-run series go when the run is forgotten; counts are per run."""

from __future__ import annotations

from rlguard.services.metrics import MonitorMetrics


def _sample(metrics: MonitorMetrics, name: str, **labels: str) -> float | None:
    return metrics.registry.get_sample_value(name, labels)


def test_per_run_series_are_counted_apart_and_removed_with_the_run() -> None:
    held = [2]
    metrics = MonitorMetrics(lambda: held[0])
    metrics.scored_rows("a", [0.5, 40.0], [0.6, 1e-9], alarms=1)
    metrics.scored_rows("b", [1.0], [0.3], alarms=0)
    assert _sample(metrics, "rlguard_transitions_scored_total", run_id="a") == 2
    assert _sample(metrics, "rlguard_alarms_total", run_id="a") == 1
    assert _sample(metrics, "rlguard_statistic_bucket", run_id="a", le="0.5") == 1
    assert _sample(metrics, "rlguard_p_value_bucket", run_id="a", le="1e-06") == 1
    assert _sample(metrics, "rlguard_runs_held") == 2
    metrics.forget("a")
    metrics.forget("never-scored")
    assert _sample(metrics, "rlguard_transitions_scored_total", run_id="a") is None
    assert _sample(metrics, "rlguard_statistic_count", run_id="a") is None
    assert _sample(metrics, "rlguard_transitions_scored_total", run_id="b") == 1
