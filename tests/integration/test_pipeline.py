"""The whole pipeline at the shipped settings: collect -> fit -> serve -> detect.

`rlguard collect` plays 300 clean Acrobot episodes of the shipped victim; `rlguard fit` fits
them exactly as `make partitions` does (k = 1024, 60% held out, 0.5% false halts per clean
episode, every score with the real forward model, an ensemble of 5 MLPs trained here, the
deployed detector chosen on synthetic perturbations); a monitor node serves the partition
over a loopback router to the env, proxy and victim nodes, which play 40 clean episodes of
other seeds and then 10 under the uniform attack. Acrobot is the domain whose attacks the
paper's distance cannot see. About 2 minutes on 2 cores (the fit is most of it).
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import pytest

from rlguard.monitor.detector import Detector
from rlguard.monitor.partition import Partition
from rlguard.monitor.scores import DynamicsScore
from rlguard.protocol import EpisodeEnd, GroundTruth, Keys, Message, Score, Transition
from rlguard.services.settings import (
    EnvNodeSettings,
    MonitorNodeSettings,
    ProxyNodeSettings,
    VictimNodeSettings,
)

from .conftest import Hub

pytestmark = pytest.mark.integration
DOMAIN = "acrobot"
CLEAN, ATTACKED = 40, 10


@pytest.fixture(scope="module")
def fitted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from rlguard.services.cli import main as rlguard

    out = tmp_path_factory.mktemp("pipeline")
    clean, partition = out / "clean.npz", out / "acrobot.npz"
    with contextlib.redirect_stdout(io.StringIO()):
        assert rlguard(["collect", "--env", DOMAIN, "--episodes", "300", "--seed", "70000",
                        "--out", str(clean), "--no-progress"]) == 0
        assert rlguard(["fit", "--data", str(clean), "--k", "1024", "--holdout-fraction", "0.6",
                        "--target-rate", "0.005", "--out", str(partition)]) == 0
    return partition


def _of(seen: list[tuple[str, Message]], kind: type) -> list:  # type: ignore[type-arg]
    return [m for _, m in seen if isinstance(m, kind)]


def test_collect_fit_serve_detect(hub: Hub, fitted: Path) -> None:
    partition = Partition.load(fitted)
    dynamics = partition.score_models["dynamics"]
    assert isinstance(dynamics, DynamicsScore)
    assert all(w.ndim == 3 and w.shape[0] == 5 for w in dynamics.weights)  # the 5 MLPs
    assert partition.k == 1024

    run = "pipeline"
    keys = Keys(run)
    for channel, key in (("end", keys.episode_end), ("score", keys.score),
                         ("truth", keys.ground_truth), ("perceived", keys.perceived_stream)):
        hub.bus.subscribe(key, channel)
    bus = hub.client()
    hub.start("monitor", MonitorNodeSettings(run_id=run, partition=fitted, bus=bus,
                                             idle_timeout_s=120))
    hub.start("proxy", ProxyNodeSettings(run_id=run, domain=DOMAIN, attack="uniform", seed=11,
                                         attack_from_episode=CLEAN, bus=bus, idle_timeout_s=120))
    hub.start("victim", VictimNodeSettings(run_id=run, domain=DOMAIN, bus=bus,
                                           idle_timeout_s=120))
    hub.start("env", EnvNodeSettings(run_id=run, domain=DOMAIN, episodes=CLEAN + ATTACKED,
                                     seed=5, bus=bus, await_nodes=["proxy", "victim", "monitor"],
                                     idle_timeout_s=120))

    def done(seen: list[tuple[str, Message]]) -> bool:
        ends = _of(seen, EpisodeEnd)
        steps = sum(e.steps for e in ends)
        return len(ends) == CLEAN + ATTACKED and all(
            len(_of(seen, kind)) >= steps for kind in (Score, Transition, GroundTruth))

    seen = hub.collect(done, timeout_s=600)
    ends = sorted(_of(seen, EpisodeEnd), key=lambda e: e.episode)
    assert [e.episode for e in ends] == list(range(CLEAN + ATTACKED))
    scores = sorted(_of(seen, Score), key=lambda s: s.global_step)
    perceived = sorted(_of(seen, Transition), key=lambda t: t.global_step)
    # Adversarial: its s or its s' perturbed (the proxy's ground truth, evaluation only).
    truth = {t.global_step: t.attacked or t.s_attacked for t in _of(seen, GroundTruth)}
    assert len(scores) == len(perceived) == sum(e.steps for e in ends)  # nothing lost
    assert {s.rule for s in scores} == {partition.deployed}

    # The served verdicts are the fitted detector's on the same perceived rows, offline.
    X = partition.layout.vectorize(np.array([t.s for t in perceived]),
                                   np.array([t.a for t in perceived]),
                                   np.array([t.s_next for t in perceived]),
                                   np.array([t.r for t in perceived]))
    offline = Detector(partition).score_episodes(X, np.array([t.episode for t in perceived]))
    np.testing.assert_allclose([s.statistic for s in scores], offline.statistic, rtol=1e-9)
    assert [s.alarm for s in scores] == offline.alarm.tolist()

    clean_ends, attacked_ends = ends[:CLEAN], ends[CLEAN:]
    clean_scores = [s for s in scores if s.episode < CLEAN]
    assert not any(truth[s.global_step] for s in clean_scores)
    # Calibrated for 0.5 false halts per 100 clean episodes (measured out of sample: 2-4.5
    # per 100 on fresh data, docs/evaluation.md): at most 3 of 40 here.
    false_halts = sum(e.outcome == "halted" for e in clean_ends)
    assert false_halts <= 3, [e.episode for e in clean_ends if e.outcome == "halted"]
    # Most clean episodes run to their end (the victim swings up in ~80 steps).
    assert sum(e.outcome == "terminated" for e in clean_ends) >= CLEAN - 3
    # The paper's rule (eq. 6) would have halted nearly every one of them.
    paper_halted = {s.episode for s in clean_scores if s.paper_alarm}
    assert len(paper_halted) >= 0.9 * CLEAN

    # Under the uniform attack, every attacked episode is halted, at or after its first
    # attacked step, within 2 steps of it.
    delays = []
    for e in attacked_ends:
        assert e.outcome == "halted", e
        mine = [s for s in scores if s.episode == e.episode]
        first_attacked = next(s.step for s in mine if truth[s.global_step])
        first_alarm = next(s.step for s in mine if s.alarm)
        assert first_alarm >= first_attacked
        delays.append(first_alarm - first_attacked)
    assert np.median(delays) <= 1 and max(delays) <= 2, delays
