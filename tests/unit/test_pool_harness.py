"""`rlguard pool` on a tiny real run: the grid's shipped partitions beside a pool of
hand-written TorchScript agents, every figure counted again here from the episodes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from rlguard.evaluation.export import collect_episodes
from rlguard.evaluation.metrics import adversarial_mask, episode_outcomes
from rlguard.evaluation.pool_transfer import (
    PoolConfig,
    evaluate_pools,
    format_pool_tables,
    pool_records,
    summarise_pools,
)
from rlguard.evaluation.transfer import PARTITION_DIR
from rlguard.monitor.conformal import clopper_pearson
from rlguard.monitor.detector import Detector
from rlguard.monitor.partition import Partition
from rlguard.services.cli import main
from rlguard.simulators.attacks import make_attack
from rlguard.simulators.pool import MANIFEST_NAME, agent_policy, load_pool

PARTITIONS = [PARTITION_DIR / "grid.npz", PARTITION_DIR / "grid-any.npz"]
CONFIG = PoolConfig(clean_episodes=6, attack_episodes=3, attacks=("uniform", "strategic"),
                    seed=612_345)


class _Linear(nn.Module):
    def __init__(self, weights: torch.Tensor, bias: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("weights", weights)
        self.register_buffer("bias", bias)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return obs @ self.weights.T + self.bias


def _controller(path: Path, right_first: bool) -> str:
    """Down (or right) while a row (a column) is left, then the other way: grid actions are
    up, down, left, right."""
    w = torch.zeros(4, 2)
    b = torch.tensor([-100.0, 4.5, -100.0, 4.5])
    if right_first:
        w[3, 0], w[1, 1], b[3] = -10.0, -0.5, 90.0
    else:
        w[1, 1], w[3, 0], b[1] = -10.0, -0.5, 90.0
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.jit.script(_Linear(w, b).eval()).save(str(path))
    return path.name


@pytest.fixture(scope="module")
def pool_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("pool")
    agents = []
    for pool, right_first, epsilon in (("validation", False, 0.3), ("test", True, 0.3),
                                       ("test", False, 0.0), ("unseen", True, 0.2)):
        name = f"{pool}-{'right' if right_first else 'down'}-eps{epsilon}"
        file = f"{pool}/{_controller(root / pool / f'{name}.pt', right_first)}"
        agents.append({"name": name, "domain": "grid", "pool": pool, "file": file,
                       "epsilon": epsilon, "hold": 1.0, "clean_return": 10.0, "origin": {}})
    (root / MANIFEST_NAME).write_text(json.dumps({"agents": agents}))
    return root


@pytest.fixture(scope="module")
def records(pool_dir: Path) -> list[dict]:
    return evaluate_pools(PARTITIONS, CONFIG, root=pool_dir)


def _recount(pool_dir: Path, name: str, partition: Path) -> dict:
    """The agent's clean halts and attacked episodes stopped, counted here from its episodes."""
    agent = next(a for a in load_pool("grid", root=pool_dir) if a.name == name)
    policy = agent_policy(agent, pool_dir, CONFIG.seed)
    detector = Detector(Partition.load(partition))
    clean = collect_episodes(policy, "grid", make_attack("none", "grid", seed=CONFIG.seed),
                             CONFIG.clean_episodes, CONFIG.seed, unperturbed_reset=False,
                             env_kwargs={})
    X = detector.partition.layout.from_batch(clean.batch)
    alarm = detector.score_episodes(X, clean.batch.episode).alarm
    halted = {int(e) for e in clean.batch.episode[alarm]}
    out = {"clean_episodes": len(set(clean.batch.episode.tolist())), "false_halts": len(halted)}
    for i, attack in enumerate(CONFIG.attacks, start=1):
        seed = CONFIG.seed + 1000 * i
        strategy = make_attack(attack, "grid", seed=seed, victim=policy)
        batch = collect_episodes(policy, "grid", strategy, CONFIG.attack_episodes, seed,
                                 env_kwargs={}).batch
        alarm = detector.score_episodes(detector.partition.layout.from_batch(batch),
                                        batch.episode).alarm
        stopped = episode_outcomes(alarm, adversarial_mask(batch.label, batch.episode),
                                   batch.episode)
        out[attack] = stopped.detected_episodes
    return out


def test_every_agent_of_every_pool_is_scored_by_every_partition(records: list[dict]) -> None:
    pairs = {(r["partition"], r["victim"], r["pool"]) for r in records}
    assert len(pairs) == len(records) == 2 * 4
    assert {r["pool"] for r in records} == {"validation", "test", "unseen"}


@pytest.mark.parametrize("partition", PARTITIONS, ids=lambda p: p.name)
@pytest.mark.parametrize("name", ["validation-down-eps0.3", "test-right-eps0.3",
                                  "unseen-right-eps0.2"])
def test_the_figures_are_the_episodes_counted(pool_dir: Path, records: list[dict],
                                              partition: Path, name: str) -> None:
    got = next(r for r in records if r["partition"] == partition.name and r["victim"] == name)
    counted = _recount(pool_dir, name, partition)
    assert (got["clean_episodes"], got["false_halts"]) == (
        counted["clean_episodes"], counted["false_halts"])
    for attack in CONFIG.attacks:
        assert got["attacks"][attack]["detected"] == counted[attack]


def test_the_per_policy_partition_halts_agents_it_was_not_fitted_on(records: list[dict]) -> None:
    # grid.npz knows the shipped victim's cells only: the noisy agents leave them
    noisy = [r for r in records if r["partition"] == "grid.npz" and "eps0.3" in r["victim"]]
    assert all(r["false_halts"] > 0 for r in noisy)


def test_pool_totals_are_the_sums_of_their_agents_and_stay_apart(records: list[dict]) -> None:
    summaries = summarise_pools(records)
    assert {(s["partition"], s["pool"]) for s in summaries} == {
        (p.name, pool) for p in PARTITIONS for pool in ("validation", "test", "unseen")}
    for s in summaries:
        rows = [r for r in records if (r["partition"], r["pool"]) == (s["partition"], s["pool"])]
        halts = sum(r["false_halts"] for r in rows)
        episodes = sum(r["clean_episodes"] for r in rows)
        assert (s["false_halts"], s["clean_episodes"], s["agents"]) == (halts, episodes,
                                                                       len(rows))
        lo, hi = clopper_pearson(halts, episodes)
        assert s["false_halts_ci95"] == pytest.approx([100 * lo, 100 * hi])
        for attack in CONFIG.attacks:
            stopped = sum(r["attacks"][attack]["detected"] for r in rows)
            assert s["attacks"][attack]["detected"] == stopped
            delays = [d for r in rows for d in r["attacks"][attack]["delays"]]
            assert len(delays) == stopped
    table = format_pool_tables(pool_records(records), CONFIG.attacks)
    assert table.index("pool `validation`") < table.index("pool `test`") < table.index(
        "pool `unseen`")
    validation, rest = table.split("pool `test`, per agent")
    test, unseen = rest.split("pool `unseen`, per agent")
    assert "test-" not in validation and "unseen-" not in validation
    assert "validation-" not in test and "unseen-" not in test
    assert "validation-" not in unseen and "test-" not in unseen and "unseen-right" in unseen


def test_the_command_writes_json_and_png(pool_dir: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    out, png = tmp_path / "pool.json", tmp_path / "pool.png"
    code = main(["pool", "--partition", str(PARTITIONS[1]), "--pool-dir", str(pool_dir),
                 "--pools", "test", "--clean-episodes", "2", "--attack-episodes", "1",
                 "--attacks", "uniform", "--json", str(out), "--png", str(png)])
    assert code == 0, capsys.readouterr().err
    payload = json.loads(out.read_text())
    assert {r["pool"] for r in payload["records"]} == {"test"}
    assert [r["clean_episodes"] for r in payload["records"] if r["row"] == "pool"] == [4]
    assert png.read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize(("args", "message"), [
    (["--partition", "absent.npz"], "no such partition file"),
    (["--partition", str(PARTITIONS[0]), "--attacks", "nonsense"], "unknown attack"),
    (["--partition", str(PARTITIONS[0]), "--clean-episodes", "0"], "must be >= 1"),
    (["--partition", str(PARTITIONS[0]), "--agent", "nobody"], "no grid agent named nobody"),
])
def test_bad_arguments_are_clear_errors(pool_dir: Path, capsys: pytest.CaptureFixture[str],
                                        args: list[str], message: str) -> None:
    assert main(["pool", "--pool-dir", str(pool_dir), *args]) == 2
    assert message in capsys.readouterr().err


def test_noise_is_seeded(pool_dir: Path) -> None:
    agent = next(a for a in load_pool("grid", "validation", pool_dir))
    obs = np.array([1.0, 4.0])
    policies = [agent_policy(agent, pool_dir, seed) for seed in (1, 1, 2)]
    runs = [[p.act(obs) for _ in range(40)] for p in policies]
    assert runs[0] == runs[1] != runs[2]
    assert len(set(runs[0])) > 1  # epsilon 0.3: random actions among the greedy ones
