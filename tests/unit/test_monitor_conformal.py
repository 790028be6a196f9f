"""Conformal p-values with an exponential tail, stratified references, episode thresholds."""

from __future__ import annotations

import bisect
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rlguard.monitor.conformal import (
    MAX_REFERENCE_POINTS,
    MIN_STRATUM_ROWS,
    Reference,
    TailReference,
    clopper_pearson,
    conformal_threshold,
    episode_maxima,
)
from rlguard.monitor.errors import MonitorError


def test_tail_reference_p_values_by_hand() -> None:
    """Clean 1, 2, 3, 4: body (1 + #>=) / 5, ties count as at least; tail scale = mean excess
    of the top points (all 4 here: 0, 1, 2, 3 -> 1.5) beyond the clean maximum."""
    ref = TailReference.fit([3.0, 1.0, 4.0, 2.0])
    assert (ref.n, ref.tail_scale, ref.tail_fraction) == (4, 1.5, 1.0)
    p = ref.p_values([0.0, 1.0, 2.5, 3.0, 4.0, 5.0, 4.0 + 3.0])
    expected = [5 / 5, 5 / 5, 3 / 5, 3 / 5, 2 / 5, math.exp(-1 / 1.5) / 5, math.exp(-2.0) / 5]
    np.testing.assert_allclose(p, expected, rtol=1e-15)
    # Just beyond the maximum the tail starts at 1 / (n + 1), below the body's last value.
    assert ref.p_values(4.0 + 1e-12) == pytest.approx(1 / 5)
    assert ref.evidence(2.5) == pytest.approx(-math.log(3 / 5))
    # Far beyond: clipped at the floor, never 0 (the evidence stays finite).
    assert ref.p_values(1e6) == 1e-300
    assert math.isfinite(float(ref.evidence(1e6)))


def test_tail_uses_the_top_fraction() -> None:
    """5000 clean scores 0..4999: the tail is the top max(20, 1 %) = 50, mean excess 24.5."""
    ref = TailReference.fit(np.arange(5000.0)[::-1])
    assert ref.tail_scale == pytest.approx(24.5)
    assert ref.tail_fraction == pytest.approx(50 / 5000)
    assert ref.p_values(4999.0 + 24.5) == pytest.approx(math.exp(-1) / 5001)
    small = TailReference.fit(np.arange(100.0))  # 1 % is 1 point: the 20-point minimum holds
    assert small.tail_scale == pytest.approx(9.5)


def test_flat_clean_scores_make_anything_above_surprising() -> None:
    """All clean scores 0 (the grid): p = 1 at 0, and 1e-9 above is a tail event."""
    ref = TailReference.fit(np.zeros(50))
    assert ref.tail_scale == 1e-9
    assert ref.p_values(0.0) == 1.0
    assert ref.p_values(1e-9) == pytest.approx(math.exp(-1) / 51)


def test_thinning_keeps_n_the_extremes_and_the_p_values() -> None:
    """Past MAX_REFERENCE_POINTS the order statistics are thinned; n, min, max and the tail
    scale stay those of the full reference and body p-values move by at most ~1/m."""
    n = 20000
    ref = TailReference.fit(np.arange(float(n)))
    assert ref.n == n and ref.sorted_scores.size == MAX_REFERENCE_POINTS
    assert (ref.sorted_scores[0], ref.sorted_scores[-1]) == (0.0, n - 1.0)
    assert ref.tail_scale == pytest.approx(99.5)  # top 200 of the full set, excess 0..199
    x = np.linspace(-1.0, n - 1.0, 997)
    exact = (1.0 + (n - np.ceil(np.clip(x, 0, None)))) / (n + 1.0)
    np.testing.assert_allclose(ref.p_values(x), exact, atol=2.0 / MAX_REFERENCE_POINTS)
    assert ref.p_values(-1.0) == 1.0


def test_tail_reference_rejects_bad_input() -> None:
    with pytest.raises(MonitorError, match="no clean scores"):
        TailReference.fit([])
    with pytest.raises(MonitorError, match="NaN or inf"):
        TailReference.fit([1.0, np.nan])
    with pytest.raises(MonitorError, match="sorted"):
        TailReference(np.array([2.0, 1.0]), 2, 1.0, 1.0)
    with pytest.raises(MonitorError, match="inconsistent"):
        TailReference(np.array([1.0, 2.0]), 1, 1.0, 1.0)
    with pytest.raises(MonitorError, match="inconsistent"):
        TailReference(np.array([1.0, 2.0]), 2, 0.0, 1.0)


def _strata_data() -> tuple[np.ndarray, np.ndarray]:
    """1000 rows, distance i / 1000 and score 10 x distance: the score grows with distance."""
    d = np.arange(1000) / 1000.0
    return 10.0 * d, d


def test_strata_edges_and_sizes() -> None:
    """Quantiles 0.5, 0.9 keep 500 / 400 / 100 rows; the 0.99 edge would leave 90 rows between
    0.9 and 0.99, fewer than MIN_STRATUM_ROWS, so it is dropped."""
    v, d = _strata_data()
    ref = Reference.fit(v, d, (0.5, 0.9, 0.99))
    np.testing.assert_allclose(ref.edges, [np.quantile(d, 0.5), np.quantile(d, 0.9)])
    assert [part.n for part in ref.parts] == [500, 400, 100]
    assert MIN_STRATUM_ROWS == 100 and ref.n == 1000


def test_a_row_is_judged_within_its_own_stratum() -> None:
    """v[499] is the maximum of the nearest stratum (p = 2/501) and below every score of the
    far stratum (p = 101/101); without strata 501 of the 1000 clean scores are at least it."""
    v, d = _strata_data()
    ref = Reference.fit(v, d, (0.5, 0.9, 0.99))
    p = ref.p_values([v[499], v[499], v[999]], [0.1, 0.95, 0.95])
    np.testing.assert_allclose(p, [2 / 501, 1.0, 2 / 101], rtol=1e-12)
    plain = Reference.fit(v)
    assert plain.edges.size == 0
    assert float(plain.p_values(v[499])) == pytest.approx(502 / 1001)
    np.testing.assert_allclose(ref.evidence([v[499]], [0.1]), -np.log(2 / 501))


def test_small_reference_has_one_stratum() -> None:
    """150 rows cannot hold two strata of 100: no edges, and no distances are needed."""
    rng = np.random.default_rng(0)
    ref = Reference.fit(rng.normal(size=150), rng.uniform(size=150), (0.5, 0.9, 0.99))
    assert ref.edges.size == 0 and len(ref.parts) == 1 and ref.n == 150
    # Tied distances (a deterministic grid: every clean distance 0) give one stratum too.
    flat = Reference.fit(rng.normal(size=1000), np.zeros(1000), (0.5, 0.9, 0.99))
    assert flat.edges.size == 0


def test_reference_errors_and_round_trip() -> None:
    v, d = _strata_data()
    ref = Reference.fit(v, d, (0.5, 0.9))
    with pytest.raises(MonitorError, match="centroid distance"):
        ref.p_values([1.0])
    with pytest.raises(MonitorError, match="1000 clean scores but 999 distances"):
        Reference.fit(v, d[:-1], (0.5,))
    with pytest.raises(MonitorError, match="need 2 parts"):
        Reference(np.array([0.5]), ref.parts[:1])
    with pytest.raises(MonitorError, match="increasing"):
        Reference(np.array([0.5, 0.5]), ref.parts)
    again = Reference.from_dict(ref.to_dict(), [p.sorted_scores for p in ref.parts])
    x, dx = np.linspace(-1, 12, 50), np.linspace(0, 1.2, 50)
    np.testing.assert_array_equal(again.p_values(x, dx), ref.p_values(x, dx))
    with pytest.raises(MonitorError, match="3 strata but 2"):
        Reference.from_dict(ref.to_dict(), [p.sorted_scores for p in ref.parts[:2]])


def test_episode_maxima_in_order_of_first_appearance() -> None:
    values = [1.0, 3.0, 2.0, 5.0, 9.0, 0.0, 1.0, 7.0]
    episodes = [2, 2, 0, 0, 5, 5, 1, 2]  # episode 2 comes back at the end
    np.testing.assert_array_equal(episode_maxima(values, episodes), [7.0, 5.0, 9.0, 1.0])
    assert episode_maxima([], []).size == 0
    with pytest.raises(MonitorError, match="2 values but 1 episode"):
        episode_maxima([1.0, 2.0], [0])


def test_conformal_threshold_by_hand() -> None:
    """10 maxima 1..10: rank ceil((1 - a)(n + 1)); 0.2 -> 9th, 0.1 -> 10th. At 0.05 no order
    statistic will do: an exponential over the top k = 5 (u = 6, mean excess 2) puts the
    exceedance at alpha at u + 2 log(k / (n alpha)) = 6 + 2 log 10."""
    m = [5.0, 1.0, 9.0, 3.0, 7.0, 2.0, 8.0, 4.0, 6.0, 10.0]
    assert conformal_threshold(m, 0.2) == (9.0, True)
    assert conformal_threshold(m, 0.5) == (6.0, True)
    assert conformal_threshold(m, 0.1) == (10.0, True)
    thr, resolved = conformal_threshold(m, 0.05)
    assert not resolved and thr == pytest.approx(6.0 + 2.0 * math.log(10.0))
    # Never below the largest maximum; one episode has no tail to fit.
    assert conformal_threshold([1.0, 1.0, 1.0, 1.0, 1.0, 9.0], 0.01) == (9.0, False)
    assert conformal_threshold([3.0], 0.1) == (3.0, False)
    assert conformal_threshold(np.zeros(300), 0.01) == (0.0, True)


@settings(max_examples=200, deadline=None)
@given(n=st.integers(1, 400), alpha=st.floats(0.001, 0.999))
def test_conformal_threshold_is_valid_and_tight(n: int, alpha: float) -> None:
    """Distinct exchangeable maxima: a new one exceeds the r-th smallest with probability
    (n + 1 - r) / (n + 1). That is <= alpha when resolved, and the next lower order statistic
    would break it (the threshold is the smallest valid one). Unresolved: the tail model over
    the top k = min(n, max(5, n // 5)) maxima, never below the largest."""
    m = np.random.default_rng(n).permutation(n).astype(float)
    thr, resolved = conformal_threshold(m, alpha)
    rank = int(np.sum(m <= thr))
    exceed = (n + 1 - rank) / (n + 1)
    if resolved:
        assert exceed <= alpha + 1e-12
        assert rank == 1 or (n + 2 - rank) / (n + 1) > alpha - 1e-12
    else:
        assert 1 / (n + 1) > alpha - 1e-12
        k = min(n, max(5, n // 5))
        tail = (n - k) + (k - 1) / 2 * math.log(k / (n * alpha)) if k >= 2 else -math.inf
        assert thr == pytest.approx(max(n - 1.0, tail), rel=1e-12, abs=1e-12)



def test_an_unresolved_deployed_threshold_holds_where_the_tail_estimate_does_not() -> None:
    """67 clean episode maxima against a target of 0.005 (unresolved: 199 needed), exponential
    clean tails, so each threshold's true exceedance is exp(-t): the tail scale's estimate puts
    the rate above the target in about half the calibration sets, its 95% upper bound in about
    one in eight."""
    rng = np.random.default_rng(11)
    alpha, over_estimate, over_bound = 0.005, 0, 0
    draws = 400
    for _ in range(draws):
        m = rng.exponential(1.0, size=67)
        t_est, resolved = conformal_threshold(m, alpha)
        t_up, _ = conformal_threshold(m, alpha, tail_confidence=0.95)
        assert not resolved and t_up >= t_est
        over_estimate += math.exp(-t_est) > alpha
        over_bound += math.exp(-t_up) > alpha
    assert over_estimate > 0.3 * draws
    assert over_bound < 0.2 * draws  # the threshold u of the tail varies too: ~12% here

def test_conformal_threshold_rejects_bad_input() -> None:
    for alpha in (0.0, 1.0, -0.1, float("nan")):
        with pytest.raises(MonitorError, match="in \\(0, 1\\)"):
            conformal_threshold([1.0, 2.0], alpha)
    with pytest.raises(MonitorError, match="zero clean episodes"):
        conformal_threshold([], 0.1)
    with pytest.raises(MonitorError, match="NaN or inf"):
        conformal_threshold([1.0, np.inf], 0.1)


def test_clopper_pearson_known_values() -> None:
    """0/10: upper 1 - 0.025^(1/10); 10/10: lower 0.025^(1/10); 5/10: [0.1871, 0.8129]."""
    lo, hi = clopper_pearson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(1 - 0.025 ** (1 / 10), rel=1e-9)
    lo, hi = clopper_pearson(10, 10)
    assert hi == 1.0 and lo == pytest.approx(0.025 ** (1 / 10), rel=1e-9)
    lo, hi = clopper_pearson(5, 10)
    assert (lo, hi) == (pytest.approx(0.187086, abs=1e-6), pytest.approx(0.812914, abs=1e-6))
    lo, hi = clopper_pearson(1, 200, confidence=0.9)
    assert lo == pytest.approx(1 - 0.95 ** (1 / 200), rel=1e-6)  # k = 1: lower = 1-(1-a)^(1/n)
    assert clopper_pearson(0, 0) == (0.0, 1.0)


def _p_by_hand(ref: Reference, score: float, distance: float) -> float:
    """The conformal p-value as the module docstring defines it, in plain floats: the stratum
    of `distance`, (1 + n * share of its scores >= s) / (n + 1) up to its maximum, the
    exponential tail beyond, clipped to [1e-300, 1]."""
    part = ref.parts[bisect.bisect_right(ref.edges.tolist(), distance)]
    s = part.sorted_scores.tolist()
    if score > s[-1]:
        p = math.exp(-(score - s[-1]) / part.tail_scale) / (part.n + 1.0)
    else:
        at_least = (len(s) - bisect.bisect_left(s, score)) / len(s)
        p = (1.0 + part.n * at_least) / (part.n + 1.0)
    return min(max(p, 1e-300), 1.0)


def test_the_compiled_p_values_are_the_definition_bit_for_bit() -> None:
    """The batch pass (`Reference.p_values`) and the one-row kernel (`kernels.p_value_of`,
    each reference of a multi-reference table, as the monitor's row kernel reads them) give
    the definition's bits: on every reference score (ties), between them, below the minimum,
    far into the tail, at the stratum edges themselves, and for a thinned reference."""
    from rlguard.monitor.conformal import reference_table
    from rlguard.monitor.kernels import p_value_of

    v, d = _strata_data()
    refs = (Reference.fit(v, d, (0.5, 0.9, 0.99)), Reference.fit(v),
            Reference.fit(np.random.default_rng(2).gamma(2.0, size=3 * MAX_REFERENCE_POINTS)))
    table = reference_table(refs)
    rng = np.random.default_rng(7)
    for i, ref in enumerate(refs):
        scores = np.concatenate([
            *(p.sorted_scores[::7] for p in ref.parts),
            rng.uniform(-1.0, 2.0 * max(p.maximum for p in ref.parts), 300),
            [max(p.maximum for p in ref.parts) * 50.0, -1e9]])
        dist = rng.choice(np.concatenate([ref.edges, rng.uniform(0, 1.2, 50)]), scores.size)
        want = np.array([_p_by_hand(ref, float(x), float(y)) for x, y in zip(scores, dist,
                                                                                strict=True)])
        np.testing.assert_array_equal(ref.p_values(scores, dist), want)
        one = np.array([p_value_of(float(x), float(y), i, *table) for x, y in zip(scores, dist,
                                                                                   strict=True)])
        np.testing.assert_array_equal(one, want)
        assert want.min() < 1e-6  # the tail was reached: the test covers both branches


