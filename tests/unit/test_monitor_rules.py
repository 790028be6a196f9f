"""Alarm rules over per-step evidence: statistics by hand, batch = online, labels."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rlguard.monitor.errors import MonitorError
from rlguard.monitor.rules import (
    RULES,
    CusumRule,
    PageHinkleyRule,
    PaperRule,
    Rule,
    StepRule,
    WindowRule,
    make_rule,
)

LABELS = ["step", "window-1", "window-3", "window-8", "cusum-0", "cusum-1", "cusum-2.5",
          "page-hinkley-0", "page-hinkley-1", "page-hinkley-0.5", "paper"]


def _online(rule: Rule, values: list[float], episodes: list[int]) -> list[float]:
    """What the monitor node does: reset at every episode start, update per step."""
    out, current = [], None
    for v, e in zip(values, episodes, strict=True):
        if e != current:
            rule.reset()
            current = e
        out.append(rule.update(v))
    return out


def test_step_and_paper_pass_the_value_through() -> None:
    values = [0.5, 3.0, 1.0, -0.25]
    assert StepRule().run(values, [0, 0, 1, 1]).tolist() == values
    paper = make_rule("paper")
    assert isinstance(paper, PaperRule) and not paper.reads_evidence
    assert StepRule.reads_evidence
    assert paper.run(values, [0, 0, 0, 0]).tolist() == values


def test_window_by_hand() -> None:
    """Mean of the last 2 values, the steps before an episode start counted at 1."""
    rule = WindowRule(2)
    np.testing.assert_array_equal(rule.run([3.0, 5.0, 0.0], [0, 0, 0]), [2.0, 4.0, 2.5])
    np.testing.assert_array_equal(rule.run([3.0, 5.0, 0.0], [0, 0, 1]), [2.0, 4.0, 0.5])
    # A window longer than the episode: mostly the clean mean.
    np.testing.assert_allclose(WindowRule(4).run([5.0, 9.0], [0, 0]), [2.0, 4.0])


def test_cusum_by_hand() -> None:
    """S = max(0, S + e - 1 - allowance)."""
    np.testing.assert_array_equal(CusumRule(1.0).run([3.0, 0.5, 4.0, 0.0], [0] * 4),
                                  [1.0, 0.0, 2.0, 0.0])
    np.testing.assert_array_equal(CusumRule(0.5).run([3.0, 3.0, 0.0], [0] * 3), [1.5, 3.0, 1.5])


def test_page_hinkley_by_hand() -> None:
    """m += e - running mean - allowance (mean from prior_weight pseudo-steps at 1);
    statistic m - min(m, 0)."""
    bare = PageHinkleyRule(allowance=0.0, prior_weight=0.0)
    # means 1, 2, 2 -> m = 0, 1, 1
    np.testing.assert_array_equal(bare.run([1.0, 3.0, 2.0], [0] * 3), [0.0, 1.0, 1.0])
    rule = PageHinkleyRule(allowance=1.0, prior_weight=20.0)
    m1 = 3.0 - 23.0 / 21.0 - 1.0  # mean (20 + 3) / 21
    m2 = m1 + 0.0 - 23.0 / 22.0 - 1.0  # below 0: the new minimum
    m3 = m2 + 5.0 - 28.0 / 23.0 - 1.0
    np.testing.assert_allclose(rule.run([3.0, 0.0, 5.0], [0] * 3), [m1, 0.0, m3 - m2],
                               rtol=1e-14)
    assert m2 < 0 < m1


def test_reset_per_episode() -> None:
    """Evidence does not carry across episodes, in run and in update."""
    rule = CusumRule(1.0)
    np.testing.assert_array_equal(rule.run([5.0, 5.0, 0.0, 3.0], [0, 0, 1, 1]), [3, 6, 0, 1])
    assert rule.statistic == 0.0  # run leaves the rule reset
    assert rule.update(5.0) == 3.0
    rule.reset()
    assert rule.statistic == 0.0 and rule.update(2.0) == 0.0
    ph = PageHinkleyRule(1.0)
    first = ph.run([9.0, 9.0], [0, 0])
    np.testing.assert_array_equal(ph.run([9.0, 9.0, 9.0, 9.0], [0, 0, 1, 1]),
                                  np.r_[first, first])
    window = WindowRule(3)
    np.testing.assert_array_equal(window.run([7.0, 7.0, 7.0], [0, 1, 2]), [3.0, 3.0, 3.0])


@settings(max_examples=150, deadline=None)
@given(
    label=st.sampled_from(LABELS),
    steps=st.lists(
        st.tuples(st.floats(0.0, 60.0, allow_nan=False), st.booleans()), min_size=1, max_size=60
    ),
)
def test_run_is_bit_identical_to_update(label: str, steps: list[tuple[float, bool]]) -> None:
    """The batch form repeats the online arithmetic exactly, over several episodes (a True
    flag starts a new episode), including an episode id that comes back later."""
    values = [v for v, _ in steps]
    ids = np.cumsum([new for _, new in steps]).tolist()
    episodes = [i % 3 for i in ids]  # ids 0, 1, 2, 0, ...: a returning id is a new episode
    batch = make_rule(label).run(values, episodes)
    online = _online(make_rule(label), values, episodes)
    assert batch.tolist() == online


def test_run_checks_lengths() -> None:
    for label in LABELS:
        with pytest.raises(MonitorError, match="3 values but 2 episode"):
            make_rule(label).run([1.0, 2.0, 3.0], [0, 0])
    assert WindowRule(4).run([], []).size == 0


def test_labels_round_trip() -> None:
    """make_rule(label).label == label, and the type and parameters are the label's."""
    for label in LABELS:
        rule = make_rule(label)
        assert rule.label == label
        assert isinstance(rule, RULES[label.rsplit("-", 1)[0] if label[-1].isdigit() else label])
    assert make_rule("window-8").window == 8  # type: ignore[attr-defined]
    assert make_rule("cusum-2.5").allowance == 2.5  # type: ignore[attr-defined]
    assert make_rule("page-hinkley-0.5").allowance == 0.5  # type: ignore[attr-defined]
    # Defaults and equivalent spellings normalise to one label.
    assert make_rule("window").label == "window-8"
    assert make_rule("cusum").label == "cusum-1"
    assert make_rule("window-08").label == "window-8"
    assert make_rule("cusum-1.0").label == "cusum-1"


@pytest.mark.parametrize(
    "label",
    ["", "nope", "windows-8", "window-0", "window-x", "window-2.5", "step-3", "paper-1",
     "cusum-abc", "page-hinkley-x", "cusum-", "window-", "cusum-nan", "cusum-inf",
     "cusum--1", "page-hinkley-nan", "page-hinkley--0.5"],
)
def test_bad_labels_rejected(label: str) -> None:
    """Unknown names, unparsable or out-of-range parameters and a dangling dash."""
    with pytest.raises(MonitorError, match=r"unknown rule|must be"):
        make_rule(label)


def test_bad_parameters_rejected() -> None:
    with pytest.raises(MonitorError, match="window must be >= 1"):
        WindowRule(0)
    for bad in (float("nan"), float("inf"), -1.0):
        with pytest.raises(MonitorError, match="allowance"):
            CusumRule(bad)
        with pytest.raises(MonitorError, match="allowance"):
            PageHinkleyRule(bad)
    with pytest.raises(MonitorError, match="prior weight"):
        PageHinkleyRule(1.0, prior_weight=-1.0)


@pytest.mark.parametrize("label", LABELS)
def test_state_restored_elsewhere_continues_bit_for_bit(label: str) -> None:
    """A rule's state taken at any step, sent through msgpack (the bus) and restored in a fresh
    rule, gives the statistics an unbroken rule gives (a monitor taking a run over)."""
    import msgpack

    rng = np.random.default_rng(3)
    values = rng.exponential(size=40).tolist()
    values[20:30] = (rng.exponential(size=10) + 3.0).tolist()  # evidence that accumulates
    unbroken = make_rule(label)
    expected = [unbroken.update(v) for v in values]
    for cut in range(1, len(values)):
        before = make_rule(label)
        for v in values[:cut]:
            before.update(v)
        after = make_rule(label)
        after.restore(msgpack.unpackb(msgpack.packb(before.state())))
        assert [after.update(v) for v in values[cut:]] == expected[cut:], (label, cut)
    fresh = make_rule(label)
    restarted = [fresh.update(v) for v in values[25:]]
    if label not in ("step", "paper", "window-1"):  # the check can fail: memory matters
        assert restarted != expected[25:]


@pytest.mark.parametrize(("label", "state", "match"), [
    ("cusum-1", {"statistic": float("nan")}, "finite"),
    ("cusum-1", {"statistic": "1"}, "finite"),
    ("cusum-1", {}, "a cusum-1 state has"),
    ("window-3", {"statistic": 1.0, "recent": [1.0, 2.0]}, "3 recent values"),
    ("page-hinkley-1", {"statistic": 0.0, "n": -1, "sum": 0.0, "m": 0.0, "min_m": 0.0},
     "step count"),
])
def test_bad_states_rejected(label: str, state: dict[str, object], match: str) -> None:
    rule = make_rule(label)
    with pytest.raises(MonitorError, match=match):
        rule.restore(state)  # type: ignore[arg-type]
