"""Per-step scores of a transition, all fitted on the same clean rows as the partition.

- `centroid`: the paper's Euclidean distance to the nearest centroid (Algorithm 2).
- `mahalanobis`: the distance to a cluster in its own shape. Clean transitions lie on a thin
  manifold (s' is a function of (s, a); cos/sin pairs lie on circles), so a perturbation that
  leaves it but stays within a centroid's spacing is invisible to the centroid distance and
  large here. Cluster j's covariance is shrunk towards the pooled covariance of its
  neighbourhood (its 8 nearest clusters, itself included), S_j' = (n_j S_j + n0 T_j) /
  (n_j + n0) with n0 = the feature width: neighbours on the same manifold share its thin
  directions, which a global pool would blur. A singleton (S_j = 0) is scored in the shape of
  n0 / (n0 + 1) T_j; a neighbourhood of singletons only falls back to the global pool.
  Eigenvalues are floored at 1e-6 of the mean feature variance so that a direction no clean
  row ever varies in stays finite. The score is the smallest distance over the `candidates`
  Euclidean-nearest clusters, so a row near a cluster boundary is judged by the cluster whose
  shape fits it.
- `dynamics`: a forward model s' - s ~ f(s, a) (a small MLP fitted with torch, evaluated here in
  numpy), and the norm of its residual in units of the clean residual spread per dimension. It
  tests the environment's physics rather than the policy's habits.

Every score is computed per row with operations whose result does not depend on the other rows
of a batch (stacked matrix-vector products, fixed-order sums), so one transition scored alone
and inside any batch gives bit-identical values.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from itertools import pairwise
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from monitor.errors import PartitionError
from monitor.features import TransitionLayout
from monitor.kernels import DYNAMICS_BLOCK, dynamics_rows, mahalanobis_rows
from monitor.nearest import CentroidSearch

__all__ = [
    "BASE_SCORES",
    "SCORE_NAMES",
    "CentroidScore",
    "DynamicsScore",
    "MahalanobisScore",
    "ScoreModel",
    "ScoringBatch",
    "fit_dynamics",
    "fit_mahalanobis",
    "score_model_from_file",
]

#: Scores with a model of their own; `combined` pools their p-values (see `monitor.detector`).
BASE_SCORES = ("centroid", "mahalanobis", "dynamics")
SCORE_NAMES = (*BASE_SCORES, "combined")


def _fixed_order_sq_norm(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """Sum of squares over the last axis, column by column (batch-independent rounding)."""
    acc = v[..., 0] * v[..., 0]
    for col in range(1, v.shape[-1]):
        acc = acc + v[..., col] * v[..., col]
    return acc


@dataclass(eq=False)
class ScoringBatch:
    """Rows being scored: raw features, the partition's scaled features, nearest centroid."""

    X: NDArray[np.float64]
    Z: NDArray[np.float64]
    distance: NDArray[np.float64]
    nearest: NDArray[np.int64]
    centroids: NDArray[np.float64]
    layout: TransitionLayout
    cache: dict[str, Any] = field(default_factory=dict)
    #: The exact nearest centroids of each row, nearest first, (n, m), when already searched.
    candidates: NDArray[np.int64] | None = None


class ScoreModel(ABC):
    """A fitted per-step score: higher means less like clean transitions."""

    name: ClassVar[str]

    @abstractmethod
    def score(self, batch: ScoringBatch) -> NDArray[np.float64]: ...

    def params(self) -> dict[str, Any]:
        return {}

    def arrays(self) -> dict[str, NDArray[Any]]:
        return {}


class CentroidScore(ScoreModel):
    """Distance to the nearest centroid: the paper's Gamma^C."""

    name = "centroid"

    def score(self, batch: ScoringBatch) -> NDArray[np.float64]:
        return batch.distance


@dataclass(eq=False)
class MahalanobisScore(ScoreModel):
    """Distance to the best-fitting of the nearest clusters, each in its own (shrunk) shape."""

    means: NDArray[np.float64]
    whiten: NDArray[np.float64]  # (k, w, w): x -> whiten_j @ (x - mean_j) has unit covariance
    candidates: int = 3
    name: ClassVar[str] = "mahalanobis"

    def __post_init__(self) -> None:
        k, w = self.means.shape
        if self.whiten.shape != (k, w, w):
            msg = f"whitening matrices of shape {self.whiten.shape}, expected {(k, w, w)}"
            raise PartitionError(msg)
        if not (np.isfinite(self.means).all() and np.isfinite(self.whiten).all()):
            raise PartitionError("mahalanobis model contains NaN or inf")
        if self.candidates < 1:
            raise PartitionError("mahalanobis needs at least one candidate cluster")
        self.means = np.ascontiguousarray(self.means, dtype=np.float64)
        self.whiten = np.ascontiguousarray(self.whiten, dtype=np.float64)

    def _candidates(self, batch: ScoringBatch, m: int) -> NDArray[np.int64]:
        """The m Euclidean-nearest clusters of each row (exact, ties to the lowest index)."""
        if batch.candidates is not None and batch.candidates.shape[1] >= m:
            return batch.candidates[:, :m]
        search = getattr(self, "_search", None)
        if search is None or search.centroids is not batch.centroids:
            search = self._search = CentroidSearch(batch.centroids)
        if len(batch.Z) == 1:
            return np.array([search.one(batch.Z[0], m)[0]], dtype=np.int64)
        return search.many(batch.Z, m)[0]

    def score(self, batch: ScoringBatch) -> NDArray[np.float64]:
        m = min(self.candidates, self.means.shape[0])
        cand = np.ascontiguousarray(self._candidates(batch, m)[:, :m])
        out = np.empty(len(batch.Z), dtype=np.float64)
        mahalanobis_rows(np.ascontiguousarray(batch.Z), cand, m, self.means, self.whiten, out)
        return out

    def params(self) -> dict[str, Any]:
        return {"candidates": int(self.candidates)}

    def arrays(self) -> dict[str, NDArray[Any]]:
        return {"means": self.means.astype(np.float32), "whiten": self.whiten.astype(np.float32)}


def fit_mahalanobis(
    Z: NDArray[np.float64],
    nearest: NDArray[np.int64],
    centroids: NDArray[np.float64],
    *,
    candidates: int = 3,
    neighbours: int = 8,
    shrink_weight: float | None = None,
) -> MahalanobisScore:
    """Per-cluster means and covariances shrunk towards their neighbourhood's (scaled space)."""
    n, w = Z.shape
    k = len(centroids)
    counts = np.bincount(nearest, minlength=k).astype(np.float64)
    means = np.zeros((k, w))
    np.add.at(means, nearest, Z)
    means /= np.maximum(counts, 1.0)[:, None]
    dev = Z - means[nearest]
    scatter = np.zeros((k, w, w))
    np.add.at(scatter, nearest, dev[:, :, None] * dev[:, None, :])
    # The shrinkage target of cluster j pools the scatter of its nearest clusters (itself
    # included): neighbours on the same manifold share its thin directions, where a global
    # pool would blur them.
    q = min(neighbours, k)
    c2 = _fixed_order_sq_norm(centroids)
    d2 = c2[:, None] + c2[None, :] - 2.0 * centroids @ centroids.T
    np.fill_diagonal(d2, -np.inf)  # a cluster is always in its own neighbourhood
    near = np.argsort(d2, axis=1, kind="stable")[:, :q]
    target = scatter[near].sum(axis=1) / np.maximum(counts[near].sum(axis=1), 1.0)[:, None, None]
    pooled = scatter.sum(axis=0) / n
    empty_hood = counts[near].sum(axis=1) <= q  # only singletons around: the global pool
    target[empty_hood] = pooled
    n0 = float(w) if shrink_weight is None else float(shrink_weight)
    cov = (scatter + n0 * target) / (counts + n0)[:, None, None]
    floor = 1e-6 * max(float(np.trace(np.cov(Z, rowvar=False).reshape(w, w))) / w, 1e-12)
    evals, evecs = np.linalg.eigh(cov)
    evals = np.maximum(evals, floor)
    whiten = np.transpose(evecs, (0, 2, 1)) / np.sqrt(evals)[:, :, None]
    # Stored in float32 (half the file); rounded now so the fitted model scores like the loaded.
    return MahalanobisScore(
        means=_f32(means), whiten=np.ascontiguousarray(_f32(whiten)), candidates=candidates
    )


def _f32(a: NDArray[np.float64]) -> NDArray[np.float64]:
    return a.astype(np.float32).astype(np.float64)


@dataclass(eq=False)
class DynamicsScore(ScoreModel):
    """Residual of a forward model f(s, a) -> s' - s, in clean residual units per dimension."""

    weights: list[NDArray[np.float64]]
    biases: list[NDArray[np.float64]]
    in_mean: NDArray[np.float64]
    in_std: NDArray[np.float64]
    out_mean: NDArray[np.float64]
    out_std: NDArray[np.float64]
    residual_std: NDArray[np.float64]
    state_dim: int
    name: ClassVar[str] = "dynamics"
    fit_info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if len(self.weights) != len(self.biases) or not self.weights:
            raise PartitionError("dynamics model needs as many weight matrices as biases")
        arrays = [*self.weights, *self.biases, self.in_mean, self.in_std, self.out_mean,
                  self.out_std, self.residual_std]
        if not all(np.isfinite(a).all() for a in arrays):
            raise PartitionError("dynamics model contains NaN or inf")
        if self.weights[-1].shape[1] != self.state_dim or self.residual_std.shape != (
            self.state_dim,
        ):
            raise PartitionError("dynamics model output does not match the state dimension")
        self.weights = [np.ascontiguousarray(wt, dtype=np.float64) for wt in self.weights]
        # The compiled forward pass trusts these shapes: a stored model must agree with itself.
        n_in, n = self.weights[0].shape[0], self.state_dim
        chained = all(a.shape[1] == b.shape[0] for a, b in pairwise(self.weights))
        biased = all(np.shape(b) == (wt.shape[1],)
                     for wt, b in zip(self.weights, self.biases, strict=True))
        sizes = [np.shape(self.in_mean), np.shape(self.in_std), np.shape(self.out_mean),
                 np.shape(self.out_std)]
        if not (chained and biased and sizes == [(n_in,), (n_in,), (n,), (n,)]):
            raise PartitionError("dynamics model layers, biases and standardisers disagree")
        self._kernel_args: tuple[NDArray[np.float64], NDArray[np.int64]] | None = None

    @property
    def n_inputs(self) -> int:
        return int(self.weights[0].shape[0])

    def predict_scaled(self, inputs: NDArray[np.float64]) -> NDArray[np.float64]:
        """The model's output (scaled s' - s) for raw (s, a) rows, one stacked product a layer."""
        h = ((inputs - self.in_mean) / self.in_std)[:, None, :]
        last = len(self.weights) - 1
        for i, (wt, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = h @ wt + b
            if i < last:
                h = np.tanh(h)
        return h[:, 0, :]

    def kernel_args(self) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """The model as `monitor.kernels` takes it: (params, layout), every array in one.

        params: in_mean, in_std, out_mean, out_std, residual_std, then each layer's weights
        (row-major) and biases; layout: n_in, n, layers, then each layer's (rows, cols).
        """
        if self._kernel_args is None:
            parts = [self.in_mean, self.in_std, self.out_mean, self.out_std, self.residual_std]
            for wt, b in zip(self.weights, self.biases, strict=True):
                parts += [wt.ravel(), b]
            layout = [self.n_inputs, self.state_dim, len(self.weights)]
            for wt in self.weights:
                layout += list(wt.shape)
            self._kernel_args = (
                np.concatenate([np.asarray(a, dtype=np.float64).ravel() for a in parts]),
                np.array(layout, dtype=np.int64))
        return self._kernel_args

    @property
    def widest(self) -> int:
        """Work buffer length for the kernels: the widest layer's input or output."""
        return max(self.n_inputs, *(wt.shape[1] for wt in self.weights))

    def score(self, batch: ScoringBatch) -> NDArray[np.float64]:
        out = np.empty(len(batch.X), dtype=np.float64)
        block = (self.widest, DYNAMICS_BLOCK)
        dynamics_rows(np.ascontiguousarray(batch.X), *self.kernel_args(), np.empty(block),
                      np.empty(block), out)
        return out

    def params(self) -> dict[str, Any]:
        return {"layers": len(self.weights), "state_dim": int(self.state_dim),
                "fit": self.fit_info}

    def arrays(self) -> dict[str, NDArray[Any]]:
        out: dict[str, NDArray[Any]] = {
            "in_mean": self.in_mean, "in_std": self.in_std, "out_mean": self.out_mean,
            "out_std": self.out_std, "residual_std": self.residual_std,
        }
        for i, (wt, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            out[f"w{i}"] = wt
            out[f"b{i}"] = b
        return out


def action_columns(layout: TransitionLayout) -> int:
    """How many columns the action takes in a transition row."""
    return layout.width - 2 * layout.state_dim - (1 if layout.include_reward else 0)


def fit_dynamics(
    X: NDArray[np.float64],
    episodes: NDArray[np.int64],
    layout: TransitionLayout,
    *,
    seed: int,
    hidden: int = 64,
    max_epochs: int = 60,
    batch_size: int = 256,
    lr: float = 2e-3,
    patience: int = 6,
    max_seconds: float = 120.0,
) -> DynamicsScore:
    """Fit f on 90% of the episodes; early stopping and residual spread on the other 10%."""
    import torch  # only fitting needs torch; scoring is numpy

    if layout.kind != "transition":
        raise PartitionError("a dynamics model needs transition rows (s, a, s')")
    n = layout.state_dim
    n_in = n + action_columns(layout)
    inputs = X[:, :n_in]
    delta = X[:, n_in : n_in + n] - X[:, :n]
    ids = np.unique(episodes)
    rng = np.random.default_rng(seed)
    held = np.isin(episodes, rng.permutation(ids)[: max(1, len(ids) // 10)])
    if held.all() or not held.any():
        held = np.zeros(len(X), dtype=bool)
        held[rng.permutation(len(X))[: max(1, len(X) // 10)]] = True
    in_mean, in_std = _standardiser(inputs[~held])
    out_mean, out_std = _standardiser(delta[~held])
    xs = (inputs - in_mean) / in_std
    ys = (delta - out_mean) / out_std

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a small MLP: threads only add contention
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    net = torch.nn.Sequential(
        torch.nn.Linear(n_in, hidden), torch.nn.Tanh(),
        torch.nn.Linear(hidden, hidden), torch.nn.Tanh(),
        torch.nn.Linear(hidden, n),
    )
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    x_tr = torch.from_numpy(xs[~held].astype(np.float32))
    y_tr = torch.from_numpy(ys[~held].astype(np.float32))
    x_va = torch.from_numpy(xs[held].astype(np.float32))
    y_va = torch.from_numpy(ys[held].astype(np.float32))
    best = (math.inf, [p.detach().clone() for p in net.parameters()])
    stale, epochs, t0 = 0, 0, time.perf_counter()
    for epochs in range(1, max_epochs + 1):  # noqa: B007 (epochs is reported)
        perm = torch.randperm(len(x_tr), generator=gen)
        net.train()
        for i in range(0, len(perm), batch_size):
            idx = perm[i : i + batch_size]
            loss = torch.nn.functional.mse_loss(net(x_tr[idx]), y_tr[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
        with torch.no_grad():
            val = float(torch.nn.functional.mse_loss(net(x_va), y_va))
        if val < best[0] * (1 - 1e-4):
            best = (val, [p.detach().clone() for p in net.parameters()])
            stale = 0
        else:
            stale += 1
        if stale >= patience or time.perf_counter() - t0 > max_seconds:
            break
    with torch.no_grad():
        for p, b in zip(net.parameters(), best[1], strict=True):
            p.copy_(b)
    torch.set_num_threads(threads)
    linears = [m for m in net if isinstance(m, torch.nn.Linear)]
    weights = [m.weight.detach().numpy().T.astype(np.float64) for m in linears]
    biases = [m.bias.detach().numpy().astype(np.float64) for m in linears]
    model = DynamicsScore(weights, biases, in_mean, in_std, out_mean, out_std,
                          np.ones(n), n)
    resid = ys[held] - model.predict_scaled(inputs[held])
    # The floor keeps a dimension the model predicts perfectly (a deterministic grid) finite.
    residual_std = np.maximum(np.sqrt(np.mean(resid * resid, axis=0)), 1e-3)
    fit_info = {"epochs": epochs, "val_mse": float(best[0]), "hidden": hidden,
                "seconds": round(time.perf_counter() - t0, 2), "seed": int(seed)}
    return DynamicsScore(weights, biases, in_mean, in_std, out_mean, out_std, residual_std, n,
                         fit_info=fit_info)


def _standardiser(a: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    mean = a.mean(axis=0)
    std = a.std(axis=0)
    return mean, np.where(std > 1e-12, std, 1.0)


def score_model_from_file(
    name: str, params: dict[str, Any], arrays: dict[str, NDArray[Any]]
) -> ScoreModel:
    """Rebuild a stored score model (the inverse of `params()` + `arrays()`)."""
    try:
        if name == "centroid":
            return CentroidScore()
        if name == "mahalanobis":
            return MahalanobisScore(
                means=arrays["means"].astype(np.float64),
                whiten=arrays["whiten"].astype(np.float64),
                candidates=int(params["candidates"]),
            )
        if name == "dynamics":
            layers = int(params["layers"])
            return DynamicsScore(
                weights=[arrays[f"w{i}"].astype(np.float64) for i in range(layers)],
                biases=[arrays[f"b{i}"].astype(np.float64) for i in range(layers)],
                in_mean=arrays["in_mean"], in_std=arrays["in_std"],
                out_mean=arrays["out_mean"], out_std=arrays["out_std"],
                residual_std=arrays["residual_std"], state_dim=int(params["state_dim"]),
                fit_info=dict(params.get("fit", {})),
            )
    except (KeyError, TypeError, ValueError) as exc:
        msg = f"stored {name!r} score is incomplete ({exc!r})"
        raise PartitionError(msg) from exc
    msg = f"unknown score {name!r}: this rlguard knows {', '.join(BASE_SCORES)}"
    raise PartitionError(msg)
