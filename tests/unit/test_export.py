"""`evaluation.export` and `rlguard simulate-data`: our transitions in the authors' text format,
read back with `rlguard.evaluation.paper_data` (the reader the evaluation uses)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rlguard.evaluation import export
from rlguard.evaluation.export import (
    EVALUATION_ENV,
    collect_episodes,
    export_domain,
    write_paper_file,
)
from rlguard.evaluation.paper_data import discover_folders, read_paper_file
from rlguard.services.cli import main
from rlguard.simulators.attacks import make_attack
from rlguard.simulators.attacks.base import AttackDecision, AttackStrategy
from rlguard.simulators.attacks.factory import domain_context
from rlguard.simulators.domains import get_domain
from rlguard.simulators.grid import GOAL_CELL, START_CELL, cell_to_xy
from rlguard.simulators.victims import load_victim

SMALL = {"clean_episodes": 2, "validation_episodes": 2, "attack_episodes": 2}


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("sim")
    for domain in ("grid", "cartpole"):
        export_domain(domain, root, seed=7, **SMALL)
    return root


def test_tree_is_the_authors_layout(exported: Path) -> None:
    folders = {(f.domain, f.folder): f for f in discover_folders(exported)}
    assert set(folders) == {(d, w) for d in ("grid", "cartpole") for w in ("w-0.7", "w-0.2")}
    hi, lo = folders[("cartpole", "w-0.7")], folders[("cartpole", "w-0.2")]
    assert [p.name for p in hi.attack_paths()] == [
        "uniform.txt",
        "strategic.txt",
        "q_attack.txt",
        "multiobj.txt",
    ]
    assert [p.name for p in lo.attack_paths()] == ["multiobj.txt"]
    assert lo.clean_path.read_bytes() == hi.clean_path.read_bytes()
    assert lo.validation_path is not None and hi.validation_path is not None
    assert lo.validation_path.read_bytes() == hi.validation_path.read_bytes()
    # validation is another draw, not a copy of the fitting set (grid: deterministic, so equal)
    assert hi.validation_path.read_bytes() != hi.clean_path.read_bytes()


@pytest.mark.parametrize("domain", ["grid", "cartpole"])
def test_files_parse_with_the_right_columns(exported: Path, domain: str) -> None:
    n = get_domain(domain).state_dim
    for folder in discover_folders(exported / domain):
        assert folder.domain == domain
        for path in (folder.clean_path, folder.validation_path):
            pf = read_paper_file(path)
            assert not pf.labelled and pf.state_dim == n
            assert len(path.read_text().splitlines()[0].split(",")) == 2 * n + 2
            assert pf.n_episodes == 2
        for path in folder.attack_paths():
            pf = read_paper_file(path)
            assert pf.labelled and pf.state_dim == n
            assert len(path.read_text().splitlines()[0].split(",")) == 2 * n + 3
            assert pf.n_episodes == 2
            assert set(np.unique(pf.batch.label)) <= set(range(7))


@pytest.mark.parametrize(("domain", "attack"), [("grid", "strategic"), ("cartpole", "uniform")])
def test_labels_and_episodes_match_what_was_run(tmp_path: Path, domain: str, attack: str) -> None:
    victim = load_victim(domain)
    strategy = make_attack(attack, domain, seed=3, victim=victim)
    got = collect_episodes(victim, domain, strategy, 3, seed=3)
    b = got.batch
    path = write_paper_file(b, tmp_path / "a.txt", labelled=True)
    back = read_paper_file(path).batch
    # full precision: every value round-trips, episodes are recovered as written
    for name in ("s", "a", "s_next", "r", "label", "episode", "step"):
        np.testing.assert_array_equal(getattr(back, name), getattr(b, name), err_msg=name)
    # the label is the vector added to that row's s' (grid: clipped to the grid)
    vectors = get_domain(domain).perturbations
    attacked = b.label != 0
    assert attacked.any()
    np.testing.assert_array_equal(b.s_next[~attacked], got.s_next_true[~attacked])
    delta = b.s_next[attacked] - got.s_next_true[attacked]
    want = vectors[b.label[attacked] - 1]
    if domain == "grid":
        low, high = np.zeros(2), np.full(2, 9.0)
        want = np.clip(got.s_next_true[attacked] + want, low, high) - got.s_next_true[attacked]
    np.testing.assert_allclose(delta, want, atol=1e-12)
    # chaining: within an episode s is the previous row's perceived s'
    same = b.episode[1:] == b.episode[:-1]
    np.testing.assert_array_equal(b.s[1:][same], b.s_next[:-1][same])
    # the reset observation is shown unperturbed (the format has no label for it)
    if domain == "grid":  # the evaluation's grid starts within one cell of the start cell
        start = np.asarray(cell_to_xy(START_CELL), dtype=np.float64)
        spread = EVALUATION_ENV["grid"]["start_spread"]
        first = b.s[b.step == 0]
        assert np.abs(first - start).max() <= spread and np.all(first == np.rint(first))
    # the victim acted on what it perceived
    assert all(victim.act(s) == a for s, a in zip(b.s, b.a[:, 0], strict=True))


def test_reset_observation_is_unperturbed_and_counted() -> None:
    victim = load_victim("cartpole")
    got = collect_episodes(victim, "cartpole", make_attack("uniform", "cartpole", seed=0), 3, 0)
    assert got.reset_withheld == 3  # uniform attacks every observation, the reset ones too
    assert np.all(got.batch.label != 0)  # every s' is still perturbed
    bare = collect_episodes(
        victim,
        "cartpole",
        make_attack("uniform", "cartpole", seed=0),
        3,
        0,
        unperturbed_reset=False,
    )
    assert bare.reset_withheld == 0
    # the same env stream: the true reset states agree, only their perception differs
    first = got.batch.step == 0
    assert not np.array_equal(got.batch.s[first], bare.batch.s[bare.batch.step == 0])


def test_deterministic_for_a_seed(tmp_path: Path) -> None:
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    for root, seed in ((a, 1), (b, 1), (c, 2)):
        export_domain("cartpole", root, seed=seed, **SMALL)
    files = sorted(p.relative_to(a) for p in a.rglob("*.txt"))
    assert len(files) == 9
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    assert (a / files[0]).read_bytes() != (c / files[0]).read_bytes()


class _EndOnStart(AttackStrategy):
    """Grid attack: every other episode, the goal observation is perceived as the start cell,
    so the next episode (starting there, unperturbed) would merge with it in the text format."""

    name = "end-on-start"

    def __init__(self) -> None:
        super().__init__(domain_context("grid"), seed=0)
        self.episode = -1

    def reset(self, seed: int | None = None) -> None:
        super().reset(seed)
        self.episode = -1 if seed is not None else self.episode + 1

    def decide(self, obs_true: np.ndarray, victim: object) -> AttackDecision:
        goal = np.asarray(cell_to_xy(GOAL_CELL), dtype=np.float64)
        if self.episode % 2 == 0 and np.array_equal(obs_true, goal):
            start = np.asarray(cell_to_xy(START_CELL), dtype=np.float64)
            return AttackDecision(True, 1, start - obs_true)
        return self._clean()


def test_episodes_that_would_merge_are_dropped(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The authors' deterministic grid: every episode starts where the attack ends the previous.
    monkeypatch.setattr(export, "EVALUATION_ENV", {})
    victim = load_victim("grid")
    got = collect_episodes(victim, "grid", _EndOnStart(), 4, seed=0)
    assert got.dropped >= 2
    assert got.batch.n_episodes == 4
    back = read_paper_file(write_paper_file(got.batch, tmp_path / "m.txt", labelled=True)).batch
    np.testing.assert_array_equal(back.episode, got.batch.episode)
    assert back.n_episodes == 4


def test_clean_file_refuses_labels(tmp_path: Path) -> None:
    victim = load_victim("grid")
    got = collect_episodes(victim, "grid", make_attack("uniform", "grid", seed=0), 1, seed=0)
    with pytest.raises(Exception, match="clean file"):
        write_paper_file(got.batch, tmp_path / "c.txt", labelled=False)


def test_cli_writes_tree_and_rejects_bad_arguments(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "tree"
    args = ["simulate-data", "--out", str(out), "--domains", "grid", "--quiet"]
    small = ["--attack-episodes", "1", "--clean-episodes", "1", "--validation-episodes", "1"]
    assert main([*args, *small]) == 0
    assert {(f.domain, f.folder) for f in discover_folders(out)} == {
        ("grid", "w-0.7"),
        ("grid", "w-0.2"),
    }
    capsys.readouterr()
    assert main([*args, "--attack-episodes", "0"]) == 2
    assert "--attack-episodes" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["simulate-data", "--out", str(out), "--domains", "grid,pong"])
    assert exc.value.code == 2
    assert "pong" in capsys.readouterr().err
