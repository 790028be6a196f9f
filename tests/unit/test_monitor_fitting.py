"""fit_monitor on the toy rotation: calibrated thresholds, the deployed choice, detection."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from rlguard.monitor import fitting
from rlguard.monitor.conformal import conformal_threshold
from rlguard.monitor.detector import Detector
from rlguard.monitor.errors import PartitionError
from rlguard.monitor.features import TransitionLayout
from rlguard.monitor.fitting import DEFAULT_RULES, FitConfig, candidate_names, fit_monitor
from rlguard.monitor.splits import episode_masks
from rlguard.monitor.synthetic import FAMILIES, perturb_episodes
from tests.hand_models import LAYOUT, ROTATION_CONFIG, rotation_episodes, rotation_monitor

REPO = Path(__file__).resolve().parents[2]


def _halted_episodes(det: Detector, X: np.ndarray, episodes: np.ndarray) -> int:
    return int(np.unique(episodes[det.score_episodes(X, episodes).alarm]).size)


def test_every_candidate_is_calibrated_on_threshold_episodes_the_choice_never_saw() -> None:
    """The threshold part of the calibration episodes is split by episode: one half chooses the
    deployed detector, the other sets every detector's threshold (the conformal order statistic
    of its clean episode maxima there) and its rate bound. Served by `Detector`, a threshold
    halts exactly the recorded number of those episodes, at most target x episodes. Fails if
    the thresholds are set, or the rate reported, on the episodes that made the choice."""
    m = rotation_monitor()
    p = m.partition
    names = candidate_names(("centroid", "mahalanobis", "dynamics", "combined"), DEFAULT_RULES)
    assert [d.name for d in p.detectors] == names
    rf = m.config.reference_fraction
    _, thr_mask = episode_masks(m.ep_cal, (rf, 1 - rf), m.config.seed + 1)
    thr_ids = set(np.unique(m.ep_cal[thr_mask]).tolist())
    sel = p.selection
    chose, reported = set(sel["selection_episode_ids"]), set(sel["threshold_episode_ids"])
    assert sel["disjoint"] and not chose & reported and chose | reported == thr_ids
    assert len(thr_ids) == 40 and sel["threshold_episodes"] == 20 == sel["selection_episodes"]
    assert sel["reference_episodes"] == 20
    rows = np.isin(m.ep_cal, sorted(reported))
    X_thr, ep_thr = m.X_cal[rows], m.ep_cal[rows]
    for cal in p.detectors:
        det = Detector(p, cal.name)
        verdicts = det.score_episodes(X_thr, ep_thr)
        maxima = [verdicts.statistic[ep_thr == e].max() for e in np.unique(ep_thr)]
        assert (cal.threshold, cal.resolved) == conformal_threshold(maxima, 0.1), cal.name
        halted = _halted_episodes(det, X_thr, ep_thr)
        assert halted == cal.halted, cal.name
        assert cal.resolved and cal.episodes == 20 and cal.target_rate == 0.1
        assert halted <= 0.1 * 20, cal.name
    assert sel["rate_bound"] == p.calibrated(p.deployed).rate_bound > 0.1


def test_unresolved_target_is_above_the_clean_maximum() -> None:
    """40 threshold episodes cannot resolve 1 false halt in 100: every threshold is marked
    unresolved, lies at or above the largest clean statistic, and halts no calibration
    episode."""
    m = rotation_monitor()
    config = FitConfig(k=12, seed=0, target_rate=0.01, scores=("centroid", "mahalanobis"),
                       rules=("step", "cusum-1"), deploy="mahalanobis/step")
    p = fit_monitor(m.X_fit, m.ep_fit, m.X_cal, m.ep_cal, layout=LAYOUT, env_id="rotation",
                    config=config)
    assert [d.name for d in p.detectors] == ["centroid/step", "centroid/cusum-1",
                                             "mahalanobis/step", "mahalanobis/cusum-1"]
    rf = config.reference_fraction
    _, thr_mask = episode_masks(m.ep_cal, (rf, 1 - rf), config.seed + 1)
    X_thr, ep_thr = m.X_cal[thr_mask], m.ep_cal[thr_mask]
    for cal in p.detectors:
        assert not cal.resolved and cal.halted == 0
        stat = Detector(p, cal.name).score_episodes(X_thr, ep_thr).statistic
        assert cal.threshold >= stat.max()
        assert _halted_episodes(Detector(p, cal.name), X_thr, ep_thr) == 0
        # The deployed promise takes the tail scale's upper bound, above its estimate.
        maxima = Detector(p, cal.name).score_episodes(X_thr, ep_thr)
        by_episode = np.array([maxima.statistic[ep_thr == e].max()
                               for e in dict.fromkeys(ep_thr.tolist())])
        assert cal.threshold == conformal_threshold(
            by_episode, 0.01, tail_confidence=fitting.DEPLOYED_TAIL_CONFIDENCE)[0]
        assert cal.threshold > conformal_threshold(by_episode, 0.01)[0]


def _expected_choice(table: dict, target_rate: float) -> str:  # type: ignore[type-arg]
    """By the documented order: detection within the tie margin of the best; then a threshold
    that holds out of sample (at most twice the target), the shorter delay, the lower
    out-of-sample rate, the earlier candidate."""
    names = list(table)
    best = max(row["mean_detection"] for row in table.values())
    tied = [n for n in names if table[n]["mean_detection"] >= best - fitting._TIE]
    return min(tied, key=lambda n: (
        table[n]["cv_false_halt_rate"] > 2 * target_rate,
        table[n]["mean_delay"] if table[n]["mean_delay"] is not None else float("inf"),
        table[n]["cv_false_halt_rate"],
        names.index(n)))


def test_deployed_is_the_best_candidate_on_synthetic_perturbations() -> None:
    """Every family was tried on every candidate; the deployed detector is the documented
    choice among them and detects most synthetic episodes."""
    p = rotation_monitor().partition
    table = p.selection["candidates"]
    assert p.deployed == p.selection["deployed"] and p.deployed in table
    assert list(table) == [d.name for d in p.detectors]
    assert p.selection["families"] == list(FAMILIES)
    assert all(set(row["per_family"]) == set(FAMILIES) for row in table.values())
    assert all(0.0 <= row["cv_false_halt_rate"] <= 1.0 for row in table.values())
    assert p.deployed == _expected_choice(table, p.selection["target_rate"])
    # The centroid distance alone misses most of these perturbations; the shape and
    # physics scores catch them: the choice is not the paper's score here.
    assert table["centroid/step"]["mean_detection"] < 0.3
    assert table[p.deployed]["mean_detection"] > 0.95
    assert not p.deployed.startswith("centroid/")


def test_deployed_detector_on_fresh_clean_and_perturbed_episodes() -> None:
    """Fresh clean episodes: false halts near the 10 % target. The same episodes perceived
    0.2 (20 noise sigmas) off in s_0 from o_11 on: every episode not already halted before the
    push is halted at or after it."""
    p = rotation_monitor().partition
    det = Detector(p)
    X, ep = rotation_episodes(100, 40, seed=12, first_episode=1000)
    step = np.tile(np.arange(40), 100)
    clean = det.score_episodes(X, ep)
    early = {int(e) for e in np.unique(ep[clean.alarm & (step < 10)])}
    assert _halted_episodes(det, X, ep) <= 20
    attacked = X.copy()
    attacked[step >= 10, 3] += 0.2  # s'_0 of rows 10.. is o_11..; s_0 of rows 11..
    attacked[step >= 11, 0] += 0.2
    v = det.score_episodes(attacked, ep)
    np.testing.assert_array_equal(v.alarm[step < 10], clean.alarm[step < 10])  # causal
    detected = 0
    for e in np.unique(ep):
        if int(e) in early:
            continue
        hits = np.flatnonzero(v.alarm[ep == e])
        assert hits.size and hits[0] >= 10, int(e)
        detected += 1
    assert detected == 100 - len(early) >= 80


def test_large_perturbation_detected_by_every_shape_and_physics_score() -> None:
    """A teleport (s' off by 0.5 on one row per episode) raises every non-centroid step
    detector at that row in every episode."""
    p = rotation_monitor().partition
    X, ep = rotation_episodes(20, 40, seed=13, first_episode=2000)
    X[np.tile(np.arange(40), 20) == 25, 4] += 0.5
    at = np.tile(np.arange(40), 20) == 25
    for score in ("mahalanobis", "dynamics", "combined"):
        v = Detector(p, f"{score}/step").score_episodes(X, ep)
        assert v.alarm[at].all(), score


def test_given_deploy_and_unknown_deploy() -> None:
    m = rotation_monitor()
    config = FitConfig(k=12, seed=0, target_rate=0.1, scores=("centroid",), rules=("step",),
                       deploy="centroid/step")
    p = fit_monitor(m.X_fit, m.ep_fit, m.X_cal, m.ep_cal, layout=LAYOUT, env_id="rotation",
                    config=config)
    assert p.deployed == "centroid/step"
    assert {k: p.selection[k] for k in ("chosen_by", "deployed", "disjoint")} == {
        "chosen_by": "given", "deployed": "centroid/step", "disjoint": False}
    # No choice was made: every threshold episode sets the thresholds.
    assert p.selection["threshold_episodes"] == p.detectors[0].episodes == 40
    assert set(p.score_models) == {"centroid"} and set(p.references) == {"centroid"}
    bad = FitConfig(k=12, seed=0, scores=("centroid",), rules=("step",), deploy="centroid/cusum-1")
    with pytest.raises(PartitionError, match="not a candidate"):
        fit_monitor(m.X_fit, m.ep_fit, m.X_cal, m.ep_cal, layout=LAYOUT, env_id="rotation",
                    config=bad)


def _no_training(*_args: object, **_kwargs: object) -> None:
    raise AssertionError("fit_monitor trained a dynamics model it was not asked for")


def test_scores_without_dynamics_train_no_network(monkeypatch: pytest.MonkeyPatch) -> None:
    """centroid + mahalanobis: no forward model is fitted and `combined` (which needs all
    three base scores) is not a candidate; a state-only layout drops dynamics by itself."""
    monkeypatch.setattr(fitting, "fit_dynamics", _no_training)
    m = rotation_monitor()
    config = FitConfig(k=12, seed=0, target_rate=0.1, scores=("centroid", "mahalanobis"))
    p = fit_monitor(m.X_fit, m.ep_fit, m.X_cal, m.ep_cal, layout=LAYOUT, env_id="rotation",
                    config=config)
    assert set(p.score_models) == {"centroid", "mahalanobis"}
    assert {d.name.split("/")[0] for d in p.detectors} == {"centroid", "mahalanobis"}
    assert p.deployed is not None and p.deployed.startswith("mahalanobis/")
    state = TransitionLayout(2, kind="state")
    Xs_fit, Xs_cal = m.X_fit[:, 3:5], m.X_cal[:, 3:5]
    q = fit_monitor(Xs_fit, m.ep_fit, Xs_cal, m.ep_cal, layout=state, env_id="rotation",
                    config=FitConfig(k=12, seed=0, target_rate=0.1))
    assert set(q.score_models) == {"centroid", "mahalanobis"}
    assert {d.name.split("/")[0] for d in q.detectors} == {"centroid", "mahalanobis"}
    # No synthetic perturbations for state rows: every candidate ties at 0 detection and the
    # out-of-sample false halts decide.
    assert q.selection["families"] == []
    assert all(row["mean_detection"] == 0.0 for row in q.selection["candidates"].values())
    assert q.deployed == _expected_choice(q.selection["candidates"], q.selection["target_rate"])


def test_calibration_needs_two_episodes() -> None:
    m = rotation_monitor()
    one = m.ep_cal == m.ep_cal[0]
    with pytest.raises(PartitionError, match="at least 2 held-out clean episodes, got 1"):
        fit_monitor(m.X_fit, m.ep_fit, m.X_cal[one], m.ep_cal[one], layout=LAYOUT,
                    env_id="rotation", config=ROTATION_CONFIG)


def test_synthetic_families_perturb_from_their_start() -> None:
    """Rows before a family's start are the clean rows, the first perturbed row differs in s'
    (families that move every step), the chain s_t+1 = s'_t holds, and the action and reward
    columns are never touched."""
    m = rotation_monitor()
    X, ep = m.X_cal[:400], m.ep_cal[:400]
    std, mean = X[:, :2].std(0), X[:, :2].mean(0)
    sets = perturb_episodes(X, ep, LAYOUT, std, mean, seed=0)
    assert [s.family for s in sets] == list(FAMILIES)
    for ps in sets:
        np.testing.assert_array_equal(ps.episode, ep)
        np.testing.assert_array_equal(ps.X[:, [2, 5]], X[:, [2, 5]])
        for e, start in ps.attack_start.items():
            rows = np.flatnonzero(ep == e)
            np.testing.assert_array_equal(ps.X[rows[:start]], X[rows[:start]])
            assert 0 <= start < 20
            # Spikes hit a random 20 % of rows; scaling leaves a state at the mean put.
            if not ps.family.startswith(("spikes", "scale")):
                assert not np.array_equal(ps.X[rows[start], 3:5], X[rows[start], 3:5]), ps.family
            # Chained: s of each row is s' of the row before.
            np.testing.assert_array_equal(ps.X[rows[1:], :2], ps.X[rows[:-1], 3:5])
        assert not np.array_equal(ps.X, X), ps.family


def test_forward_model_scales_come_from_fit_episodes_it_never_trained_on() -> None:
    """A real forward-model fit (the torch ensemble, small): fit_monitor localizes it with the
    clean residuals of the fit episodes the model did not train on, never its training rows,
    on which it is tighter."""
    import torch

    torch.set_num_threads(1)
    X_fit, ep_fit = rotation_episodes(30, 40, seed=21)
    X_cal, ep_cal = rotation_episodes(30, 40, seed=22, first_episode=100)
    config = replace(ROTATION_CONFIG, scores=("dynamics",), rules=("step",))
    model_rows, scale_rows = fitting.dynamics_split(ep_fit, config)
    assert model_rows.any() and scale_rows.any() and not (model_rows & scale_rows).any()
    model = fitting.fit_dynamics(X_fit[model_rows], ep_fit[model_rows], LAYOUT, seed=0,
                                 max_epochs=30, max_seconds=30)
    p = fit_monitor(X_fit, ep_fit, X_cal, ep_cal, layout=LAYOUT, env_id="rotation",
                    config=config, dynamics=model)
    near = p.nearest(p.transform(X_fit))[1]
    served = p.score_models["dynamics"]
    own = model.localized(X_fit[scale_rows], near[scale_rows], p.k,
                          centroids=p.centroids).cluster_scale
    trained = model.localized(X_fit[model_rows], near[model_rows], p.k,
                              centroids=p.centroids).cluster_scale
    np.testing.assert_array_equal(served.cluster_scale, own)
    assert not np.array_equal(served.cluster_scale, trained)


@pytest.mark.slow
def test_fit_monitor_with_the_mlp_end_to_end(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The real thing: every score with the torch forward model; saved and loaded, the
    deployed detector halts at most ~target of fresh clean episodes and catches a push."""
    import torch

    from rlguard.monitor.partition import Partition

    torch.set_num_threads(1)
    m = rotation_monitor()
    p = fit_monitor(m.X_fit, m.ep_fit, m.X_cal, m.ep_cal, layout=LAYOUT, env_id="rotation",
                    config=ROTATION_CONFIG)
    assert p.score_models["dynamics"].params()["fit"]["epochs"] >= 1
    q = Partition.load(p.save(tmp_path / "mlp.npz"))
    det = Detector(q)
    X, ep = rotation_episodes(100, 40, seed=14, first_episode=3000)
    assert _halted_episodes(det, X, ep) <= 25
    X[np.tile(np.arange(40), 100) == 20, 4] += 0.5
    v = det.score_episodes(X, ep)
    halted_by_20 = [v.alarm[ep == e][:21].any() for e in np.unique(ep)]
    assert np.mean(halted_by_20) >= 0.95


def _biased_behaviour_maxima() -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Clean episode maxima of two rules over 4 behaviours of 100 threshold episodes each:
    under `step` all behaviours look alike; under `window-16` behaviour 2's maxima sit 2.5
    higher (a biased residual added up over the window)."""
    rng = np.random.default_rng(3)
    groups = np.repeat(np.arange(4), 100)
    step = rng.normal(size=400)
    window = rng.normal(size=400) + np.where(groups == 2, 2.5, 0.0)
    return {"dynamics/step": step, "dynamics/window-16": window}, groups


def _equal_lengths(groups: np.ndarray) -> fitting.Behaviours:
    """Behaviours whose episodes all have the longest length: each one's full-length
    threshold is its own threshold at the target."""
    return fitting.Behaviours(groups, np.full(groups.size, 100), 100)


def _synthetic_table(maxima: dict[str, np.ndarray], groups: np.ndarray | None) -> dict:  # type: ignore[type-arg]
    """Both rules detect every synthetic perturbation; window-16 is the faster."""
    table = {}
    for name, m in maxima.items():
        table[name] = {"mean_detection": 1.0,
                       "mean_delay": 0.0 if "window" in name else 2.0,
                       "cv_false_halt_rate": fitting._cross_false_halts(m, 0.005, 0)}
        if groups is not None:
            table[name].update(fitting.mixture_columns(name, m, _equal_lengths(groups), 0.005))
    return table


def test_a_mixture_deploys_the_rule_of_shorter_memory_among_equals() -> None:
    """No behaviour is biased: both rules hold on every left-out behaviour and in the random
    halvings, and both detect everything. For a mixture (a partition for any policy) the
    per-step rule wins over the faster window, which would add up an unseen agent's steady
    misfit; for one behaviour the shorter delay wins, as before."""
    rng = np.random.default_rng(11)
    groups = np.repeat(np.arange(4), 100)
    maxima = {"dynamics/step": rng.normal(size=400), "dynamics/window-16": rng.normal(size=400)}
    table = _synthetic_table(maxima, groups)
    for name in maxima:
        assert fitting.choice_key(table[name], 0.005)[:2] == (0.0, False)
    assert table["dynamics/step"]["memory"] == 1 and table["dynamics/window-16"]["memory"] == 16
    assert fitting._choose(list(maxima), table, 0.005) == "dynamics/step"
    assert fitting._choose(list(maxima), _synthetic_table(maxima, None), 0.005) == (
        "dynamics/window-16")
    cusum = fitting.mixture_columns("dynamics/cusum-1", maxima["dynamics/step"],
                                    _equal_lengths(groups), 0.005)
    assert cusum["memory"] is None  # unbounded: last among equals
    assert fitting.choice_key({**table["dynamics/step"], **cusum}, 0.005)[2] == math.inf


def test_leaving_a_behaviour_out_rejects_the_rule_that_halts_it() -> None:
    """Random halvings hold the biased behaviour on both sides, so the accumulating rule's
    threshold passes them and its shorter delay would win; left out, the biased behaviour is
    halted about a third of the time, and `step` (which treats every behaviour alike) wins."""
    maxima, groups = _biased_behaviour_maxima()
    names = list(maxima)
    table = _synthetic_table(maxima, groups)
    window, step = table["dynamics/window-16"], table["dynamics/step"]
    assert window["cv_false_halt_rate"] <= 2 * 0.005  # the halvings see nothing wrong
    assert step["cv_false_halt_rate"] <= 2 * 0.005
    rates = window["behaviour_false_halt_rates"]
    assert list(rates) == ["0", "1", "2", "3"]
    held = maxima["dynamics/window-16"][groups == 2]
    others = maxima["dynamics/window-16"][groups != 2]
    # Equal lengths: each other group's own threshold at the target, and the pooled one.
    threshold = max(conformal_threshold(others, 0.005)[0], *(
        conformal_threshold(maxima["dynamics/window-16"][groups == g], 0.005)[0]
        for g in (0, 1, 3)))
    assert rates["2"] == np.mean(held > threshold) > 0.2
    assert rates["0"] == rates["1"] == rates["3"] == 0.0
    assert window["behaviour_false_halt_max"] == rates["2"]
    assert window["behaviour_false_halt_mean"] == pytest.approx(rates["2"] / 4)
    assert step["behaviour_false_halt_mean"] <= 2 * 0.005
    assert fitting._choose(names, table, 0.005) == "dynamics/step"
    # Without behaviour groups the choice is the one of before: the shorter delay.
    assert fitting._choose(names, _synthetic_table(maxima, None), 0.005) == "dynamics/window-16"


def test_when_no_rule_holds_on_a_left_out_behaviour_the_lowest_rate_wins() -> None:
    """Every behaviour biased under one rule or the other: neither mean is within twice the
    target, and the one that halts left-out behaviours less is deployed, whatever its delay."""
    maxima, groups = _biased_behaviour_maxima()
    rng = np.random.default_rng(4)
    maxima["dynamics/step"] = rng.normal(size=400) + np.where(groups == 1, 1.5, 0.0)
    table = _synthetic_table(maxima, groups)
    step, window = table["dynamics/step"], table["dynamics/window-16"]
    assert 2 * 0.005 < step["behaviour_false_halt_mean"] < window["behaviour_false_halt_mean"]
    assert fitting._choose(list(maxima), table, 0.005) == "dynamics/step"


def test_one_behaviour_group_chooses_exactly_as_without_groups() -> None:
    """One group (one --data batch) has nothing to leave out: the selection table and the
    deployed detector are those of a fit without groups."""
    m = rotation_monitor()
    config = replace(ROTATION_CONFIG, scores=("centroid", "mahalanobis"))
    kwargs = {"layout": LAYOUT, "env_id": "rotation", "config": config}
    plain = fit_monitor(m.X_fit, m.ep_fit, m.X_cal, m.ep_cal, **kwargs)
    one = fit_monitor(m.X_fit, m.ep_fit, m.X_cal, m.ep_cal, groups=np.zeros_like(m.ep_cal),
                      **kwargs)
    assert one.deployed == plain.deployed
    # Equal-length episodes of one behaviour: the full-length threshold raises nothing.
    assert one.detectors == plain.detectors
    assert "full_length" in one.selection
    one.selection.pop("full_length")
    assert one.selection == plain.selection
    assert not any("behaviour_false_halt_mean" in r for r in one.selection["candidates"].values())


def test_behaviour_groups_of_a_fit_are_its_calibration_episodes_per_group() -> None:
    """Two behaviours (the calibration episodes split in two by id): every candidate's rates
    are those of a threshold set on the other behaviour's selection-episode maxima; groups
    that change within an episode, or do not match the rows, are refused."""
    m = rotation_monitor()
    config = replace(ROTATION_CONFIG, scores=("centroid", "mahalanobis"))
    groups = (m.ep_cal >= np.median(np.unique(m.ep_cal))).astype(np.int64)
    p = fit_monitor(m.X_fit, m.ep_fit, m.X_cal, m.ep_cal, layout=LAYOUT, env_id="rotation",
                    config=config, groups=groups)
    sel_mask = np.isin(m.ep_cal, p.selection["selection_episode_ids"])
    X_thr, ep_thr, g_thr = m.X_cal[sel_mask], m.ep_cal[sel_mask], groups[sel_mask]
    ids = list(dict.fromkeys(ep_thr.tolist()))
    ep_group = np.array([g_thr[ep_thr == e][0] for e in ids])
    assert set(ep_group.tolist()) == {0, 1}
    for cal in p.detectors:
        stat = Detector(p, cal.name).score_episodes(X_thr, ep_thr).statistic
        maxima = np.array([stat[ep_thr == e].max() for e in ids])
        row = p.selection["candidates"][cal.name]
        for g in (0, 1):
            # Every episode 40 steps: the other behaviour's own threshold, or the pooled one.
            others = ep_group != g
            threshold = max(conformal_threshold(maxima[others], config.target_rate)[0],
                            conformal_threshold(maxima[ep_group == 1 - g],
                                                config.target_rate)[0])
            expected = float(np.mean(maxima[ep_group == g] > threshold))
            assert row["behaviour_false_halt_rates"][str(g)] == pytest.approx(expected)
        rates = list(row["behaviour_false_halt_rates"].values())
        assert row["behaviour_false_halt_mean"] == pytest.approx(np.mean(rates))
        assert row["behaviour_false_halt_max"] == max(rates)
    mixed = groups.copy()
    mixed[1] = 1 - mixed[0]
    with pytest.raises(PartitionError, match="constant within each"):
        fit_monitor(m.X_fit, m.ep_fit, m.X_cal, m.ep_cal, layout=LAYOUT, env_id="rotation",
                    config=config, groups=mixed)
    with pytest.raises(PartitionError, match="shape"):
        fit_monitor(m.X_fit, m.ep_fit, m.X_cal, m.ep_cal, layout=LAYOUT, env_id="rotation",
                    config=config, groups=groups[:-1])


def test_a_behaviour_that_ends_early_is_held_for_the_longest_episode() -> None:
    """Two behaviours, as Acrobot's mixture has them: one scores high per step and ends in 50
    steps, the other scores low and runs 500. The pooled threshold holds for both as recorded,
    but an agent that scores like the first for 500 steps is halted about 1 episode in 10
    beside it; the full-length threshold keeps that agent within 2.5x the target (the tail
    model's estimate from 300 maxima falls a little short of it). Fails if the threshold
    is not raised per behaviour, or raised from the wrong episode length."""
    rng = np.random.default_rng(11)
    short, long_, rate = 50, 500, 0.005
    fast = rng.exponential(1.0, size=(300, short)).max(axis=1)
    slow = rng.exponential(0.5, size=(300, long_)).max(axis=1)
    maxima = np.r_[fast, slow]
    behaviours = fitting.Behaviours(np.repeat([0, 1], 300),
                                    np.repeat([short, long_], 300), long_)
    pooled, _ = conformal_threshold(maxima, rate)
    raised, _ = fitting._threshold(maxima, rate, behaviours)
    per = fitting.full_length_thresholds(maxima, behaviours, rate)
    assert raised == max(pooled, *(t for t, _ in per.values())) == per["0"][0] > pooled
    assert per["0"][1] is False  # 300 episodes cannot resolve 1 - 0.995^(1/10): extrapolated
    # The recorded episodes stay within the target under both thresholds ...
    assert np.mean(maxima > pooled) <= rate
    # ... but fresh 500-step episodes of the fast behaviour do so only under the raised one.
    fresh = np.concatenate([rng.exponential(1.0, size=(1000, long_)).max(axis=1)
                            for _ in range(4)])
    assert np.mean(fresh > pooled) > 0.04
    assert np.mean(fresh > raised) <= 2.5 * rate
    # The slow behaviour's own full-length threshold is its plain one (it already runs 500).
    assert per["1"] == conformal_threshold(slow, rate)


def test_a_fit_for_any_policy_deploys_each_behaviours_full_length_threshold() -> None:
    """Two behaviours of the rotation, one with its calibration episodes cut to 10 of their 40
    steps: every stored threshold is the largest of the pooled one and each behaviour's
    threshold for a 40-step episode of its steps (its episodes' maxima at
    1 - (1 - rate)^(L / 40)), counted here on the threshold episodes the fit lists, and the
    short behaviour raises some. Fails if the deployed thresholds are not raised."""
    m = rotation_monitor()
    config = replace(ROTATION_CONFIG, scores=("centroid", "mahalanobis"))
    step = np.concatenate([np.arange(n) for n in np.unique(m.ep_cal, return_counts=True)[1]])
    keep = (m.ep_cal % 2 == 0) | (step < 10)
    X_cal, ep_cal = m.X_cal[keep], m.ep_cal[keep]
    p = fit_monitor(m.X_fit, m.ep_fit, X_cal, ep_cal, layout=LAYOUT, env_id="rotation",
                    config=config, groups=(ep_cal % 2).astype(np.int64))
    rows = np.isin(ep_cal, p.selection["threshold_episode_ids"])
    X_thr, ep_thr = X_cal[rows], ep_cal[rows]
    ids = list(dict.fromkeys(ep_thr.tolist()))
    behaviour = np.array([e % 2 for e in ids])
    steps = np.array([np.sum(ep_thr == e) for e in ids])
    assert set(steps[behaviour == 1].tolist()) == {10} and set(steps[behaviour == 0]) == {40}
    raised = 0
    for cal in p.detectors:
        stat = Detector(p, cal.name).score_episodes(X_thr, ep_thr).statistic
        maxima = np.array([stat[ep_thr == e].max() for e in ids])
        pooled, _ = conformal_threshold(maxima, config.target_rate,
                                        tail_confidence=fitting.DEPLOYED_TAIL_CONFIDENCE)
        own = [conformal_threshold(maxima[behaviour == b],
                                   1 - (1 - config.target_rate) ** (n / 40))[0]
               for b, n in ((0, 40), (1, 10))]
        assert cal.threshold == pytest.approx(max(pooled, *own)), cal.name
        raised += cal.threshold > pooled
    assert raised > 0
    assert p.selection["full_length"]["episode_steps"] == 40


@pytest.mark.parametrize("domain", ["grid", "cartpole", "mountaincar", "acrobot"])
def test_every_shipped_any_file_deploys_its_full_length_threshold(domain: str) -> None:
    """The shipped -any files are fitted with the full-length raise: each stored threshold is
    the largest of its pooled and per-behaviour thresholds, and resolved only where the one
    that binds is."""
    from rlguard.monitor.partition import Partition

    p = Partition.load(REPO / "monitor" / "partitions" / f"{domain}-any.npz")
    full = p.selection["full_length"]
    for cal in p.detectors:
        per = full["thresholds"][cal.name]
        assert cal.threshold == max(full["pooled_thresholds"][cal.name], *per.values())
        binding = max(per, key=per.get)
        if per[binding] == cal.threshold:
            assert cal.resolved <= full["resolved"][cal.name][binding]
