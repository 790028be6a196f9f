"""The demo's observer: the stepping rate is scores over the time between the first and last."""

from __future__ import annotations

from rlguard.protocol import Score, encode
from rlguard.services.bus import Delivery
from rlguard.services.demo import Observer


def _score(step: int) -> bytes:
    return encode(Score(run_id="demo", episode=0, step=step, global_step=step, distance=0.5,
                        nearest_cluster=3, threshold=1.0, alarm=False, rule="centroid/step",
                        paper_threshold=0.7, paper_alarm=False, partition_id="abc",
                        statistic=0.2, score=0.5, p_value=0.8))


def test_steps_per_s_counts_the_intervals_between_scores() -> None:
    observer = Observer(clean_episodes=1)
    assert observer.steps_per_s() is None
    for i in range(11):  # 11 scores, 10 intervals over 0.02 s: 500 steps/s
        observer.take(Delivery("score", "rlguard/demo/monitor/score", _score(i),
                               received_at=1000.0 + 0.002 * i))
    assert observer.scores == 11
    assert abs(observer.steps_per_s() - 500.0) < 1e-6
    observer.take(Delivery("score", "rlguard/demo/monitor/score", b"\x00junk"))
    assert observer.scores == 11 and observer.errors  # a bad message counts nowhere
