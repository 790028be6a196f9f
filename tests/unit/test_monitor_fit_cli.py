"""`rlguard fit`: fit on clean episodes, calibrate on held-out episodes, write a partition.

The forward model is the least-squares one of `tests.hand_models` (no network is trained in a
default test); everything else is what `rlguard fit` runs.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

from rlguard.monitor import fitting
from rlguard.monitor.features import TransitionLayout
from rlguard.monitor.partition import Partition
from rlguard.monitor.splits import episode_masks
from rlguard.protocol.batch import TransitionBatch
from rlguard.services.commands import fit
from tests.hand_models import linear_dynamics


@pytest.fixture(autouse=True)
def _least_squares_dynamics(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(fitting, "fit_dynamics", linear_dynamics)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rlguard")
    sub = parser.add_subparsers(dest="command", required=True)
    fit.register(sub)
    return parser


def _batch(n_episodes: int = 10, length: int = 7, labelled: bool = False, seed: int = 0,
           drift: float = 0.1) -> TransitionBatch:
    rng = np.random.default_rng(seed)
    n = n_episodes * length
    s = rng.normal(size=(n, 2))
    label = np.zeros(n, dtype=np.int64)
    if labelled:
        label[3] = 2
    return TransitionBatch(
        domain="toy",
        s=s,
        a=rng.integers(0, 2, n),
        s_next=s + drift,
        r=np.ones(n),
        episode=np.repeat(np.arange(n_episodes), length),
        step=np.tile(np.arange(length), n_episodes),
        terminated=np.tile(np.arange(length) == length - 1, n_episodes),
        truncated=np.zeros(n, dtype=bool),
        label=label,
    )


def test_fit_writes_calibrated_partition(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Holdout is whole episodes, split again into reference and threshold episodes; the file
    carries layout, env, every score, every candidate detector and the deployed one."""
    data = _batch().save(tmp_path / "clean.npz")
    out = tmp_path / "p.npz"
    args = _parser().parse_args(
        ["fit", "--data", str(data), "--k", "5", "--holdout-fraction", "0.3",
         "--target-rate", "0.2", "--rules", "step,window-4", "--out", str(out)]
    )
    assert args.func(args) == 0
    p = Partition.load(out, expected_layout=TransitionLayout(2), expected_env_id="toy")
    assert p.fit_stats.n_train == 7 * 7 and p.k == 5
    # The toy moves by a fixed drift, whatever the action: a displacement score too (pooled in
    # physics; displacement alone is a candidate only when named).
    assert set(p.score_models) == {"centroid", "mahalanobis", "dynamics", "displacement"}
    assert len(p.score_models["displacement"].moves) == 1  # type: ignore[attr-defined]
    assert [d.name for d in p.detectors] == [
        f"{s}/{r}" for s in ("centroid", "mahalanobis", "physics", "dynamics", "combined")
        for r in ("step", "window-4")]
    # ceil(0.3 * 10) = 3 held-out episodes: a third (1) gives the references, 2 the thresholds:
    # one chooses the deployed detector, the other sets the thresholds.
    sel = p.selection
    assert (sel["reference_episodes"], sel["selection_episodes"],
            sel["threshold_episodes"]) == (1, 1, 1)
    assert all(d.episodes == 1 and not d.resolved and d.target_rate == 0.2
               for d in p.detectors)
    assert p.deployed in {d.name for d in p.detectors}
    assert p.meta == {"data": "clean.npz", "episodes": 10, "policies": [], "policy_specific": True}
    printed = capsys.readouterr().out
    assert p.partition_id in printed and f"{p.deployed}" in printed and "<- deployed" in printed


def test_policy_independent_fit_leaves_each_batch_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """With --policy-independent, each --data batch is one behaviour: every candidate carries
    the false-halt rate of each batch under a threshold set on the others' episodes (a biased
    one shows), and the table prints them; a policy-specific fit of the same batches carries
    none."""
    first = _batch(30, seed=1).save(tmp_path / "a.npz")
    second = _batch(30, seed=2, drift=0.12).save(tmp_path / "b.npz")
    out = tmp_path / "p.npz"
    argv = ["fit", "--data", str(first), "--data", str(second), "--k", "4",
            "--holdout-fraction", "0.6", "--target-rate", "0.05", "--rules", "step,window-4",
            "--out", str(out)]
    args = _parser().parse_args([*argv, "--policy-independent"])
    assert args.func(args) == 0
    p = Partition.load(out)
    cands = p.selection["candidates"]
    for row in cands.values():
        rates = row["behaviour_false_halt_rates"]
        assert list(rates) == ["0", "1"]
        assert all(0.0 <= v <= 1.0 for v in rates.values())
        assert row["behaviour_false_halt_mean"] == pytest.approx(sum(rates.values()) / 2)
        assert row["behaviour_false_halt_max"] == max(rates.values())
    # The second batch drifts faster than the first: the forward model fitted on both is off
    # for each, a window adds that bias up over 4 steps, and a threshold set on one batch's
    # episodes halts most of the other's (which one depends on the rows the model trained on).
    window = cands["dynamics/window-4"]["behaviour_false_halt_rates"]
    assert min(window.values()) == 0.0 and max(window.values()) > 0.5
    assert cands[p.deployed]["behaviour_false_halt_mean"] <= 2 * 0.05
    assert "leave-1-out mean" in capsys.readouterr().out
    args = _parser().parse_args(argv)
    assert args.func(args) == 0
    specific = Partition.load(out).selection["candidates"]
    assert not any("behaviour_false_halt_rates" in row for row in specific.values())
    assert "leave-1-out" not in capsys.readouterr().out


def test_fit_deploy_and_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--deploy names the served detector; a bad rule or detector is an argparse error, a bad
    rate an error message and exit code 2."""
    data = _batch().save(tmp_path / "clean.npz")
    out = tmp_path / "p.npz"
    argv = ["fit", "--data", str(data), "--k", "4", "--out", str(out)]
    args = _parser().parse_args([*argv, "--rules", "cusum-0.5", "--deploy",
                                 "mahalanobis/cusum-0.5"])
    assert args.func(args) == 0
    p = Partition.load(out)
    assert p.deployed == "mahalanobis/cusum-0.5" and p.selection["chosen_by"] == "given"
    for bad in (["--rules", "cusum-nan"], ["--rules", "nope"], ["--deploy", "centroid"]):
        with pytest.raises(SystemExit):
            _parser().parse_args([*argv, *bad])
    args = _parser().parse_args([*argv, "--target-rate", "1.5"])
    assert args.func(args) == 2
    assert "--target-rate must be in (0, 1)" in capsys.readouterr().err
    args = _parser().parse_args([*argv, "--deploy", "centroid/window-4", "--rules", "step"])
    assert args.func(args) == 2
    assert "is not a candidate" in capsys.readouterr().err


def test_fit_no_reward_and_standard(tmp_path: Path) -> None:
    """--no-reward drops the reward column; --scaling standard records the scaling."""
    data = _batch().save(tmp_path / "clean.npz")
    out = tmp_path / "p.npz"
    argv = ["fit", "--data", str(data), "--k", "3", "--no-reward", "--scaling", "standard"]
    args = _parser().parse_args([*argv, "--out", str(out)])
    assert args.func(args) == 0
    p = Partition.load(out)
    assert p.layout == TransitionLayout(2, include_reward=False)
    assert p.scaling is not None


def test_fit_refuses_attacked_rows(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A batch with nonzero labels is not clean: exit code 2 and a message."""
    data = _batch(labelled=True).save(tmp_path / "dirty.npz")
    args = _parser().parse_args(
        ["fit", "--data", str(data), "--k", "3", "--out", str(tmp_path / "p.npz")]
    )
    assert args.func(args) == 2
    assert "nonzero label" in capsys.readouterr().err


def test_fit_reports_unreadable_data(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A missing batch file is reported, not raised."""
    args = _parser().parse_args(
        ["fit", "--data", str(tmp_path / "none.npz"), "--k", "3", "--out", str(tmp_path / "p")]
    )
    assert args.func(args) == 2
    assert "no such file" in capsys.readouterr().err


def test_split_is_by_episode() -> None:
    """No episode is split between fit and holdout."""
    ep = np.repeat(np.arange(20), 5)
    fit_mask, hold_mask = episode_masks(ep, (0.75, 0.25), seed=1)
    assert not set(ep[fit_mask]) & set(ep[hold_mask])
    assert len(set(ep[hold_mask])) == 5


def test_a_partition_for_any_policy_chooses_among_bounded_rules() -> None:
    """--policy-independent without --rules leaves out CUSUM and Page-Hinkley (unbounded
    memory adds up an unseen agent's steady misfit); given rules are kept as given."""
    from rlguard.services.commands.fit import candidate_rules

    base = ["fit", "--data", "x.npz", "--out", "p.npz"]
    args = _parser().parse_args([*base, "--policy-independent"])
    rules = candidate_rules(args.rules, args.policy_independent)
    assert rules == ("step", "window-4", "window-8", "window-16")
    args = _parser().parse_args(base)
    assert "cusum-1" in candidate_rules(args.rules, args.policy_independent)
    args = _parser().parse_args([*base, "--policy-independent", "--rules", "cusum-1,step"])
    assert candidate_rules(args.rules, args.policy_independent) == ("cusum-1", "step")


def test_fit_warns_when_the_clean_data_repeats_itself(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """One deterministic trace replayed in every episode: a warning naming --obs-noise."""
    varied = _batch(n_episodes=12)
    replayed = _batch(n_episodes=1, length=7)
    b = TransitionBatch.concatenate([replayed.renumbered(i) for i in range(12)])
    for batch, name in ((varied, "varied"), (b, "replayed")):
        batch.save(tmp_path / f"{name}.npz")
        args = _parser().parse_args(["fit", "--data", str(tmp_path / f"{name}.npz"), "--k", "3",
                                     "--scores", "centroid", "--out", str(tmp_path / "p.npz")])
        assert args.func(args) == 0
        err = capsys.readouterr().err
        warned = "warning: only 7 of 84 clean transitions are distinct (1 distinct episodes of 12)"
        assert (warned in err) == (name == "replayed"), err
        assert ("rlguard collect --obs-noise SIGMA" in err) == (name == "replayed")


def test_fit_prints_what_the_deployed_detector_catches(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The printed smallest offset and drift per dimension are `catch_limits` of the deployed
    detector on the first --catch-episodes held-out episodes: recomputed here from the saved
    partition and the same rows. A drift breaks s' - s and the dynamics score sees it; the
    numbers are real ones, not placeholders. --catch-episodes 0 skips it, < 0 is refused."""
    from rlguard.monitor.detector import Detector
    from rlguard.monitor.sensitivity import catch_limits

    batch = _batch(n_episodes=40, length=20, drift=0.3)
    data = batch.save(tmp_path / "clean.npz")
    out = tmp_path / "p.npz"
    argv = ["fit", "--data", str(data), "--k", "8", "--holdout-fraction", "0.5",
            "--target-rate", "0.1", "--rules", "step,window-4", "--deploy", "dynamics/step",
            "--out", str(out), "--catch-episodes", "12"]
    args = _parser().parse_args(argv)
    assert args.func(args) == 0
    printed = capsys.readouterr().out
    p = Partition.load(out)
    layout = TransitionLayout(2)
    X = layout.from_batch(batch)
    _, hold = episode_masks(batch.episode, (0.5, 0.5), 0)
    rows, ep = fit.catch_rows(X[hold], batch.episode[hold], 12)
    assert np.unique(ep).size == 12
    want = catch_limits(Detector(p), rows, ep)
    assert want.drift[0] is not None and want.drift[0] < 50  # the dynamics score sees a drift
    assert "\n".join("  " + line for line in want.lines()) in printed
    assert "smallest caught within 10 steps" in printed and "dynamics/step" in printed
    args = _parser().parse_args([*argv[:-1], "0"])
    assert args.func(args) == 0
    assert "smallest caught" not in capsys.readouterr().out
    args = _parser().parse_args([*argv[:-1], "-1"])
    assert args.func(args) == 2
    assert "--catch-episodes must be >= 0" in capsys.readouterr().err


def test_fit_choose_minimax_deploys_the_smallest_worst_case(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--choose minimax deploys, among the candidates whose threshold holds out of sample, the
    one whose largest uncaught offset (then drift) is smallest, recomputed here; the synthetic
    choice is kept in the selection; a candidate failing the out-of-sample test is never
    considered; --deploy with it is refused."""
    from dataclasses import replace

    from rlguard.monitor.detector import Detector
    from rlguard.monitor.sensitivity import admissible, catch_limits, minimax_choice

    batch = _batch(n_episodes=40, length=20, drift=0.3)
    data = batch.save(tmp_path / "clean.npz")
    out = tmp_path / "p.npz"
    argv = ["fit", "--data", str(data), "--k", "8", "--target-rate", "0.1",
            "--rules", "step,window-4", "--out", str(out), "--catch-episodes", "12"]
    args = _parser().parse_args([*argv, "--choose", "minimax"])
    assert args.func(args) == 0
    p = Partition.load(out)
    names = admissible(p)
    assert names and p.deployed == names[0] and p.deployed in p.selection["minimax"]
    assert p.selection["synthetic_choice"] in p.selection["candidates"]
    X = TransitionLayout(2).from_batch(batch)
    _, hold = episode_masks(batch.episode, (0.5, 0.5), 0)
    rows, ep = fit.catch_rows(X[hold], batch.episode[hold], 12)
    worst = {n: catch_limits(Detector(p, n), rows, ep) for n in names}
    key = {n: (w.worst("offset"), w.worst("drift")) for n, w in worst.items()}
    assert key[p.deployed] == min(key.values())
    assert f"clean std, {p.deployed}:" in capsys.readouterr().out  # its limits are printed
    # A candidate whose halvings halt too often is not admissible, whatever it catches.
    bad = {n: dict(r) for n, r in p.selection["candidates"].items()}
    bad[p.deployed]["cv_false_halt_rate"] = 1.0
    q = replace(p, selection={**p.selection, "candidates": bad})
    assert p.deployed not in admissible(q)
    assert minimax_choice(q, rows, ep)[0] != p.deployed
    args = _parser().parse_args([*argv, "--choose", "minimax", "--deploy", "dynamics/step"])
    assert args.func(args) == 2
