"""The transition layout `s..., a, s'..., r` and per-dimension scaling."""

from __future__ import annotations

import numpy as np
import pytest

from rlguard.monitor.errors import PartitionError
from rlguard.monitor.features import Scaling, TransitionLayout
from rlguard.protocol.batch import TransitionBatch


def test_width_and_column_order() -> None:
    """Columns are s, a, s', r in the authors' order; width 2n+2 or 2n+1."""
    layout = TransitionLayout(state_dim=2)
    assert layout.width == 6
    assert TransitionLayout(2, include_reward=False).width == 5
    row = layout.vectorize([1.0, 2.0], 3, [4.0, 5.0], -1.0)
    np.testing.assert_array_equal(row, [1, 2, 3, 4, 5, -1])
    no_r = TransitionLayout(2, include_reward=False).vectorize([1.0, 2.0], 3, [4.0, 5.0], -1.0)
    np.testing.assert_array_equal(no_r, [1, 2, 3, 4, 5])


def test_batch_vectorize_matches_rows() -> None:
    """A batch gives the same rows as one call per transition."""
    rng = np.random.default_rng(0)
    s, sn = rng.normal(size=(5, 3)), rng.normal(size=(5, 3))
    a, r = rng.integers(0, 2, 5), rng.normal(size=5)
    layout = TransitionLayout(3)
    X = layout.vectorize(s, a, sn, r)
    assert X.shape == (5, 8)
    for i in range(5):
        np.testing.assert_array_equal(X[i], layout.vectorize(s[i], a[i], sn[i], r[i]))


def test_state_layout_is_perceived_next_state() -> None:
    """The Section 6.2 baseline sees s' alone."""
    layout = TransitionLayout(2, kind="state")
    assert layout.width == 2
    np.testing.assert_array_equal(layout.vectorize([1.0, 2.0], 0, [3.0, 4.0], 1.0), [3, 4])


def test_from_batch() -> None:
    """A recorded batch vectorizes to (N, width)."""
    n = 4
    batch = TransitionBatch(
        domain="toy",
        s=np.arange(8.0).reshape(n, 2),
        a=np.array([0, 1, 0, 1]),
        s_next=np.arange(8.0).reshape(n, 2) + 1,
        r=np.ones(n),
        episode=np.zeros(n, dtype=np.int64),
        step=np.arange(n),
        terminated=np.zeros(n, dtype=bool),
        truncated=np.zeros(n, dtype=bool),
        label=np.zeros(n, dtype=np.int64),
    )
    X = TransitionLayout(2).from_batch(batch)
    np.testing.assert_array_equal(X[1], [2, 3, 1, 3, 4, 1])


def test_wrong_state_dim_rejected() -> None:
    """States that do not match state_dim raise PartitionError."""
    with pytest.raises(PartitionError, match="state_dim 2"):
        TransitionLayout(2).vectorize([1.0, 2.0, 3.0], 0, [1.0, 2.0, 3.0], 0.0)
    with pytest.raises(PartitionError, match="state_dim must be"):
        TransitionLayout(0)


def test_scaling_constant_column() -> None:
    """A constant column gets std 1 rather than a division by zero."""
    X = np.array([[1.0, 5.0], [3.0, 5.0]])
    sc = Scaling.fit(X)
    np.testing.assert_array_equal(sc.apply(X), [[-1, 0], [1, 0]])


def test_layout_dict_round_trip() -> None:
    """The layout record in a partition file reads back equal."""
    for layout in (
        TransitionLayout(4),
        TransitionLayout(1, False),
        TransitionLayout(3, kind="state"),
        TransitionLayout(3, action_dim=2),
    ):
        assert TransitionLayout.from_dict(layout.to_dict()) == layout


def test_continuous_action_columns() -> None:
    """A Box action's components sit between s and s'; width 2n + m + 1."""
    layout = TransitionLayout(2, action_dim=3)
    assert layout.width == 8
    row = layout.vectorize([1.0, 2.0], [0.1, 0.2, 0.3], [4.0, 5.0], -1.0)
    np.testing.assert_array_equal(row, [1, 2, 0.1, 0.2, 0.3, 4, 5, -1])
    batch = layout.vectorize(np.ones((2, 2)), [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]],
                             np.zeros((2, 2)), [0.0, 1.0])
    np.testing.assert_array_equal(batch[1], [1, 1, 0.4, 0.5, 0.6, 0, 0, 1])
    with pytest.raises(PartitionError, match="action_dim 3"):
        layout.vectorize([1.0, 2.0], [0.1, 0.2], [4.0, 5.0], -1.0)


def test_layout_record_without_action_dim_is_one_column() -> None:
    """A layout recorded before continuous actions reads back with one action column."""
    old = {"state_dim": 4, "include_reward": True, "kind": "transition"}
    assert TransitionLayout.from_dict(old) == TransitionLayout(4)
    assert TransitionLayout.from_dict(old).width == 10
