"""`rlguard transfer` on the grid: shipped partitions, shipped and evaluation-only victims."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rlguard.evaluation.transfer import (
    PARTITION_DIR,
    TRANSFER_DIR,
    TransferConfig,
    VictimRef,
    domain_partitions,
    domain_victims,
    evaluate_domain,
    format_table,
)
from rlguard.monitor.conformal import clopper_pearson
from rlguard.services.cli import main
from rlguard.simulators.victims import default_checkpoint_path

SMALL = TransferConfig(clean_episodes=20, attack_episodes=10, attacks=("uniform", "mo-0.7"))


def test_victims_are_the_shipped_one_then_the_evaluation_only_ones() -> None:
    refs = domain_victims("grid")
    assert refs[0] == VictimRef("shipped", default_checkpoint_path("grid"))
    assert [r.name for r in refs[1:-1]] == sorted(p.stem for p in TRANSFER_DIR.glob("grid-*.npz"))
    assert refs[-1] == VictimRef("heuristic", Path("heuristic"))
    assert len(refs) >= 4
    assert [p.name for p in domain_partitions("grid")] == ["grid.npz", "grid-any.npz"]


@pytest.fixture(scope="module")
def grid_records() -> list[dict]:
    victims = [VictimRef("shipped", default_checkpoint_path("grid")),
               VictimRef("grid-seed1", TRANSFER_DIR / "grid-seed1.npz")]
    return evaluate_domain("grid", SMALL, victims=victims,
                           partitions=[PARTITION_DIR / "grid.npz", PARTITION_DIR / "grid-any.npz"])


def _record(records: list[dict], partition: str, victim: str) -> dict:
    return next(r for r in records if r["partition"] == partition and r["victim"] == victim)


def test_the_per_policy_partition_halts_every_clean_episode_of_another_victim(
    grid_records: list[dict],
) -> None:
    own = _record(grid_records, "grid.npz", "shipped")
    other = _record(grid_records, "grid.npz", "grid-seed1")
    assert (own["false_halts"], own["clean_episodes"]) == (0, 20)
    assert other["false_halts"] == 20  # another shortest path: cells the partition never saw
    lo, hi = clopper_pearson(20, 20)
    assert other["false_halts_ci95"] == pytest.approx([100 * lo, 100 * hi])
    assert own["attacks"]["uniform"]["detection"] == 1.0


def test_the_policy_independent_partition_serves_both_victims(grid_records: list[dict]) -> None:
    for victim in ("shipped", "grid-seed1"):
        r = _record(grid_records, "grid-any.npz", victim)
        assert r["policy_specific"] is False
        assert r["victim_seen_in_fit"] is (victim == "shipped")
        assert r["false_halts"] == 0
        for attack in ("uniform", "mo-0.7"):
            assert r["attacks"][attack]["hurts"]
            assert r["attacks"][attack]["detection"] == 1.0


def test_table_has_a_row_per_pair(grid_records: list[dict]) -> None:
    table = format_table(grid_records, SMALL.attacks).splitlines()
    assert len(table) == 2 + 4
    # The shipped partition records its policy: the retrained victim is not among them.
    assert table[4].startswith("| grid | grid.npz | `centroid/step` | grid-seed1 | no | 100.0 [")
    assert table[5].startswith(
        "| grid | grid-any.npz | `physics/step` | grid-seed1 | no | 0.0")


def test_cli_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "t.json"
    code = main(["transfer", "--domains", "grid", "--clean-episodes", "3", "--attack-episodes",
                 "2", "--attacks", "uniform", "--partition", str(PARTITION_DIR / "grid-any.npz"),
                 "--json", str(out)])
    assert code == 0
    records = json.loads(out.read_text())
    assert {r["victim"] for r in records} == {r.name for r in domain_victims("grid")}
    assert all(r["false_halts"] == 0 for r in records)
    assert "grid-any.npz" in capsys.readouterr().out


def test_cli_evaluates_a_given_victim(tmp_path: Path) -> None:
    out = tmp_path / "v.json"
    code = main(["transfer", "--domains", "grid", "--clean-episodes", "3", "--attack-episodes",
                 "2", "--attacks", "uniform", "--victim", str(default_checkpoint_path("grid")),
                 "--victim", str(TRANSFER_DIR / "grid-dynaq5.npz"), "--json", str(out)])
    assert code == 0
    records = json.loads(out.read_text())
    pairs = {(r["partition"], r["victim"]): r["false_halts"] for r in records}
    assert pairs == {("grid.npz", "shipped"): 0, ("grid-any.npz", "shipped"): 0,
                     ("grid.npz", "grid-dynaq5"): 3, ("grid-any.npz", "grid-dynaq5"): 0}
    assert main(["transfer", "--victim", str(default_checkpoint_path("grid"))]) == 2
