"""The transition-space partition of Algorithm 1: k-means centroids, radii (eq. 6), scoring, file.

Scoring goes through `rlguard.monitor.nearest.CentroidSearch`, built once per partition: candidates
from the expanded form `|c|^2 - 2 z.c` (one float32 GEMM for a batch), settled with the direct
`sqrt(sum((z - c)^2))`, summed column by column, and rows with a candidate within a proven
rounding bound of the best searched by brute force, so one row and the same row inside a batch
give bit-identical results (those of a brute-force search).
"""

from __future__ import annotations

import hashlib
import json
import math
import warnings
import zipfile
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rlguard.monitor.conformal import Reference, rate_upper_bound
from rlguard.monitor.errors import MonitorError, PartitionError
from rlguard.monitor.features import Scaling, TransitionLayout, resolve_scaling
from rlguard.monitor.nearest import CentroidSearch, nearest_centroid
from rlguard.monitor.scores import (
    CentroidScore,
    DisplacementScore,
    MahalanobisScore,
    ScoreModel,
    score_model_from_file,
)

__all__ = [
    "PARTITION_FORMAT_VERSION",
    "CalibratedDetector",
    "FitStats",
    "Partition",
    "PartitionError",
    "fit_partition",
    "nearest_centroid",
]

PARTITION_FORMAT_VERSION = 2
_FORMAT_NAME = "rlguard-partition"
_BASE_ARRAYS = ("centroids", "radii", "radii_std", "member_counts", "scaling_mean", "scaling_std")
_SEP = "__"


@dataclass(frozen=True)
class CalibratedDetector:
    """A detector's threshold, set on `episodes` clean calibration episodes for `target_rate`.

    `resolved` is False when there were too few episodes to resolve the rate (the threshold is
    then the largest clean statistic); `halted` counts calibration episodes above it.
    """

    name: str
    threshold: float
    target_rate: float
    episodes: int
    resolved: bool
    halted: int

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "threshold": float(self.threshold),
            "target_rate": float(self.target_rate),
            "episodes": int(self.episodes),
            "resolved": bool(self.resolved),
            "halted": int(self.halted),
        }

    @property
    def rate_bound(self) -> float:
        """95% upper confidence bound on the false-halt rate per clean episode
        (`rlguard.monitor.conformal.rate_upper_bound`)."""
        return rate_upper_bound(self.halted, self.episodes)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CalibratedDetector:
        return cls(
            name=str(data["name"]),
            threshold=float(data["threshold"]),
            target_rate=float(data["target_rate"]),
            episodes=int(data["episodes"]),
            resolved=bool(data["resolved"]),
            halted=int(data["halted"]),
        )


@dataclass(frozen=True)
class FitStats:
    """How the partition was fitted; `k_used < k_requested` when k exceeded the distinct rows."""

    n_train: int
    n_distinct: int
    inertia: float
    seed: int
    k_requested: int
    k_used: int
    n_init: int = 1
    max_iter: int = 300
    empty_dropped: int = 0

    @property
    def capped(self) -> bool:
        return self.k_used < self.k_requested

    def to_dict(self) -> dict[str, Any]:
        return {
            "n_train": int(self.n_train),
            "n_distinct": int(self.n_distinct),
            "inertia": float(self.inertia),
            "seed": int(self.seed),
            "k_requested": int(self.k_requested),
            "k_used": int(self.k_used),
            "n_init": int(self.n_init),
            "max_iter": int(self.max_iter),
            "empty_dropped": int(self.empty_dropped),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> FitStats:
        return cls(**{k: data[k] for k in cls.__dataclass_fields__ if k in data})


def _centroid_only() -> dict[str, ScoreModel]:
    return {"centroid": CentroidScore()}


@dataclass(frozen=True, eq=False)
class Partition:
    """A fitted partition C with its radii beta (eq. 6), its scores and calibrated detectors.

    Centroids live in the scaled space. `score_models` are the per-step scores fitted on the
    same rows (`rlguard.monitor.scores`), `references` their clean calibration scores (p-values),
    `detectors` the calibrated thresholds, and `deployed` the detector a monitor serves by
    default, chosen without attack data (`rlguard.monitor.fitting`).
    """

    centroids: NDArray[np.float64]
    radii: NDArray[np.float64]
    member_counts: NDArray[np.int64]
    layout: TransitionLayout
    env_id: str
    fit_stats: FitStats
    scaling: Scaling | None = None
    radii_std: NDArray[np.float64] | None = None
    score_models: dict[str, ScoreModel] = field(default_factory=_centroid_only)
    references: dict[str, Reference] = field(default_factory=dict)
    detectors: tuple[CalibratedDetector, ...] = ()
    deployed: str | None = None
    #: How the deployed detector was chosen (candidates and their synthetic detection rates).
    selection: dict[str, Any] = field(default_factory=dict)
    #: What the partition was fitted on and for (spaces, policies): JSON, checksummed.
    meta: dict[str, Any] = field(default_factory=dict)
    search: CentroidSearch = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        c = self.centroids
        if c.ndim != 2 or c.shape[0] < 1 or c.shape[1] != self.layout.width:
            msg = f"centroids of shape {c.shape} do not fit layout {self.layout.describe()}"
            raise PartitionError(msg)
        k = c.shape[0]
        for name in ("radii", "member_counts"):
            if getattr(self, name).shape != (k,):
                msg = f"{name} has shape {getattr(self, name).shape}, expected ({k},)"
                raise PartitionError(msg)
        if self.radii_std is not None and self.radii_std.shape != (k,):
            msg = f"radii_std has shape {self.radii_std.shape}, expected ({k},)"
            raise PartitionError(msg)
        if not (np.isfinite(c).all() and np.isfinite(self.radii).all()):
            raise PartitionError("centroids or radii contain NaN or inf")
        if self.scaling is not None and self.scaling.mean.shape != (c.shape[1],):
            msg = f"scaling has {self.scaling.mean.shape[0]} dims, layout has {c.shape[1]}"
            raise PartitionError(msg)
        maha = self.score_models.get("mahalanobis")
        if isinstance(maha, MahalanobisScore) and maha.means.shape != c.shape:
            msg = f"mahalanobis model has {maha.means.shape[0]} clusters, partition has {k}"
            raise PartitionError(msg)
        dyn = self.score_models.get("dynamics")
        scale = getattr(dyn, "cluster_scale", None)
        if scale is not None and scale.shape[0] != k:
            msg = f"dynamics model has scales for {scale.shape[0]} clusters, partition has {k}"
            raise PartitionError(msg)
        moves = self.score_models.get("displacement")
        if isinstance(moves, DisplacementScore) and (
                self.layout.kind != "transition" or moves.state_dim != self.layout.state_dim
                or moves.action_width != self.layout.width - 2 * self.layout.state_dim
                - (1 if self.layout.include_reward else 0)):
            msg = (f"displacement model is for {moves.state_dim} state and {moves.action_width} "
                   f"action columns, the layout has {self.layout.to_dict()}")
            raise PartitionError(msg)
        names = [d.name for d in self.detectors]
        if len(set(names)) != len(names):
            raise PartitionError("a detector is calibrated twice")
        if self.deployed is not None and self.deployed not in names:
            msg = f"deployed detector {self.deployed!r} is not among the calibrated ones"
            raise PartitionError(msg)
        object.__setattr__(self, "search", CentroidSearch(c))

    @property
    def k(self) -> int:
        return int(self.centroids.shape[0])

    @property
    def scaling_name(self) -> str:
        return "raw" if self.scaling is None else "standard"

    @property
    def detector_names(self) -> tuple[str, ...]:
        return ("centroid/paper", *(d.name for d in self.detectors))

    def calibrated(self, name: str) -> CalibratedDetector | None:
        return next((d for d in self.detectors if d.name == name), None)

    def threshold_of(self, name: str) -> float:
        """A detector's threshold: 0 for the paper's rule (d - beta_j > 0), else calibrated."""
        if name == "centroid/paper":
            return 0.0
        cal = self.calibrated(name)
        if cal is None:
            msg = (f"partition {self.partition_id} has no calibrated detector {name!r} "
                   f"(it has: {', '.join(self.detector_names)}); refit with `rlguard fit`")
            raise PartitionError(msg)
        return cal.threshold

    def transform(self, X: ArrayLike) -> NDArray[np.float64]:
        """Raw feature rows -> the space the centroids live in (2-D)."""
        X2 = np.asarray(X, dtype=np.float64)
        if X2.ndim == 1:
            X2 = X2[None, :]
        if X2.ndim != 2 or X2.shape[1] != self.layout.width:
            msg = f"rows of width {X2.shape[-1]} given, partition expects {self.layout.width}"
            raise PartitionError(msg)
        return X2 if self.scaling is None else self.scaling.apply(X2)

    def nearest(self, Z: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """(distance, index) of the nearest centroid for scaled rows (exact, batch-independent)."""
        if Z.shape[0] == 1:
            j, d2 = self.search.one(Z[0])
            return np.array([math.sqrt(d2[0])]), np.array(j, dtype=np.int64)
        idx, d2 = self.search.many(Z)
        return np.sqrt(d2[:, 0]), idx[:, 0]

    def score_batch(self, X: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """(distance, nearest) arrays for raw rows: the paper's Gamma^C."""
        return self.nearest(self.transform(X))

    # -- file format ---------------------------------------------------------------------

    def _arrays(self) -> dict[str, NDArray[Any]]:
        empty = np.zeros(0, dtype=np.float64)
        std = self.radii_std if self.radii_std is not None else np.full(self.k, np.nan)
        out: dict[str, NDArray[Any]] = {
            "centroids": np.ascontiguousarray(self.centroids, dtype=np.float64),
            "radii": np.ascontiguousarray(self.radii, dtype=np.float64),
            "radii_std": np.ascontiguousarray(std, dtype=np.float64),
            "member_counts": np.ascontiguousarray(self.member_counts, dtype=np.int64),
            "scaling_mean": empty if self.scaling is None else self.scaling.mean,
            "scaling_std": empty if self.scaling is None else self.scaling.std,
        }
        for name, model in self.score_models.items():
            for arr_name, arr in model.arrays().items():
                out[f"score{_SEP}{name}{_SEP}{arr_name}"] = np.ascontiguousarray(arr)
        for name, ref in self.references.items():
            for i, part in enumerate(ref.parts):
                out[f"reference{_SEP}{name}{_SEP}{i}"] = part.sorted_scores
        return out

    def _metadata(self) -> dict[str, Any]:
        return {
            "format": _FORMAT_NAME,
            "format_version": PARTITION_FORMAT_VERSION,
            "env_id": self.env_id,
            "layout": self.layout.to_dict(),
            "scaling": self.scaling_name,
            "fit_stats": self.fit_stats.to_dict(),
            "scores": {name: m.params() for name, m in self.score_models.items()},
            "references": {name: r.to_dict() for name, r in self.references.items()},
            "detectors": [d.to_dict() for d in self.detectors],
            "deployed": self.deployed,
            "selection": self.selection,
            "meta": self.meta,
        }

    @cached_property
    def checksum(self) -> str:
        meta = json.dumps(self._metadata(), sort_keys=True)
        return _checksum(self._arrays(), meta)

    @property
    def partition_id(self) -> str:
        return self.checksum[:12]

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = json.dumps(self._metadata(), sort_keys=True)
        arrays = self._arrays()
        with path.open("wb") as f:
            np.savez_compressed(
                f,
                metadata=np.array(meta),
                checksum=np.array(_checksum(arrays, meta)),
                **arrays,
            )
        return path

    @classmethod
    def load(
        cls,
        path: str | Path,
        *,
        expected_layout: TransitionLayout | None = None,
        expected_env_id: str | None = None,
    ) -> Partition:
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                meta_text = str(data["metadata"])
                stored_sum = str(data["checksum"])
                arrays = {name: np.array(data[name]) for name in data.files
                          if name not in ("metadata", "checksum")}
        except FileNotFoundError as exc:
            msg = f"{path}: no such partition file"
            raise PartitionError(msg) from exc
        except (KeyError, ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
            msg = f"{path}: not a readable partition file ({exc})"
            raise PartitionError(msg) from exc
        try:
            meta = json.loads(meta_text)
        except json.JSONDecodeError as exc:
            msg = f"{path}: partition metadata is not valid JSON ({exc})"
            raise PartitionError(msg) from exc
        if not isinstance(meta, dict) or meta.get("format") != _FORMAT_NAME:
            msg = f"{path}: not an rlguard partition file"
            raise PartitionError(msg)
        version = meta.get("format_version")
        if version != PARTITION_FORMAT_VERSION:
            msg = (
                f"{path}: partition format version {version!r}, "
                f"this rlguard reads version {PARTITION_FORMAT_VERSION}: refit it with "
                "`rlguard fit`"
            )
            raise PartitionError(msg)
        missing = [n for n in _BASE_ARRAYS if n not in arrays]
        if missing:
            msg = f"{path}: not a readable partition file (missing {', '.join(missing)})"
            raise PartitionError(msg)
        actual_sum = _checksum(arrays, meta_text)
        if actual_sum != stored_sum:
            msg = (
                f"{path}: checksum mismatch (stored {stored_sum[:12]}, "
                f"content {actual_sum[:12]}): the file is corrupt or was modified"
            )
            raise PartitionError(msg)
        try:
            layout = TransitionLayout.from_dict(meta["layout"])
            scaling = None
            if meta["scaling"] == "standard":
                scaling = Scaling(mean=arrays["scaling_mean"], std=arrays["scaling_std"])
            std = arrays["radii_std"]
            models: dict[str, ScoreModel] = {}
            for name, params in meta["scores"].items():
                prefix = f"score{_SEP}{name}{_SEP}"
                own = {k[len(prefix):]: v for k, v in arrays.items() if k.startswith(prefix)}
                models[name] = score_model_from_file(name, params, own)
            references = {
                name: Reference.from_dict(rd, [arrays[f"reference{_SEP}{name}{_SEP}{i}"]
                                               for i in range(len(rd["parts"]))])
                for name, rd in meta["references"].items()
            }
            partition = cls(
                centroids=arrays["centroids"].astype(np.float64),
                radii=arrays["radii"].astype(np.float64),
                member_counts=arrays["member_counts"].astype(np.int64),
                layout=layout,
                env_id=str(meta["env_id"]),
                fit_stats=FitStats.from_dict(meta["fit_stats"]),
                scaling=scaling,
                radii_std=None if np.isnan(std).all() else std.astype(np.float64),
                score_models=models,
                references=references,
                detectors=tuple(CalibratedDetector.from_dict(d) for d in meta["detectors"]),
                deployed=meta["deployed"],
                selection=dict(meta.get("selection", {})),
                meta=dict(meta.get("meta", {})),
            )
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            msg = f"{path}: inconsistent partition metadata ({exc!r})"
            raise PartitionError(msg) from exc
        except (PartitionError, MonitorError) as exc:
            msg = f"{path}: {exc}"
            raise PartitionError(msg) from exc
        if expected_layout is not None and layout != expected_layout:
            msg = (
                f"{path}: partition layout is {layout.describe()}, "
                f"the stream is {expected_layout.describe()}"
            )
            raise PartitionError(msg)
        if expected_env_id is not None and partition.env_id != expected_env_id:
            msg = f"{path}: partition is for env {partition.env_id!r}, expected {expected_env_id!r}"
            raise PartitionError(msg)
        return partition


def _checksum(arrays: dict[str, NDArray[Any]], meta_text: str) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        arr = np.ascontiguousarray(arrays[name])
        h.update(f"{name}|{arr.dtype.str}|{arr.shape}|".encode())
        h.update(arr.tobytes())
    h.update(meta_text.encode())
    return h.hexdigest()


def _validate_rows(X: ArrayLike, layout: TransitionLayout) -> NDArray[np.float64]:
    arr = np.asarray(X, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[0] < 1 or arr.shape[1] != layout.width:
        msg = f"training rows of shape {arr.shape} do not fit layout {layout.describe()}"
        raise PartitionError(msg)
    if not np.isfinite(arr).all():
        raise PartitionError("training rows contain NaN or inf")
    return arr


def run_kmeans(
    Z: NDArray[np.float64],
    k: int,
    *,
    seed: int,
    n_init: int = 1,
    max_iter: int = 300,
) -> tuple[NDArray[np.float64], int, float]:
    """k-means on the distinct rows of Z, weighted by multiplicity.

    Returns (centroids, n_distinct, inertia).
    Equivalent to k-means on Z itself, cheaper when rows repeat, and safe for k >= distinct rows:
    then every distinct row is its own centroid and the inertia is 0.
    """
    from sklearn.cluster import KMeans  # the import costs ~0.5 s; only fitting needs it

    uniq, counts = np.unique(Z, axis=0, return_counts=True)
    n_distinct = len(uniq)
    if k >= n_distinct:
        return uniq.astype(np.float64), n_distinct, 0.0
    km = KMeans(
        n_clusters=k,
        n_init=n_init,
        max_iter=max_iter,
        random_state=seed,
        algorithm="lloyd",
    )
    with warnings.catch_warnings():
        # Near-duplicate rows can still trigger ConvergenceWarning; the stats say what happened.
        warnings.simplefilter("ignore")
        # float32, as every shipped partition was fitted: a refit reproduces them. (A faster
        # Lloyd of our own, 0.35% worse in inertia on the CartPole mixture, refitted a
        # cartpole-any that halted 93.5 of 100 clean episodes of an unseen agent, against 0
        # here: docs/performance.md.) The centroids are means anyway, and radii and scores are
        # recomputed in float64 from them.
        km.fit(uniq.astype(np.float32), sample_weight=counts.astype(np.float32))
    centroids = km.cluster_centers_.astype(np.float64)
    d, _ = nearest_centroid(uniq, centroids, np.einsum("ij,ij->i", centroids, centroids))
    return centroids, n_distinct, float(np.dot(counts, d * d))  # inertia, in float64


def fit_partition(
    X: ArrayLike,
    k: int,
    *,
    seed: int,
    env_id: str,
    layout: TransitionLayout,
    scaling: Scaling | str | None = None,
    n_init: int = 1,
    max_iter: int = 300,
    meta: dict[str, Any] | None = None,
) -> Partition:
    """Algorithm 1, line 11: k-means over clean transitions, radii by eq. 6.

    Members are re-assigned with the partition's own exact nearest-centroid rule, so the radii
    describe exactly what `score` will report; clusters left empty are dropped.
    """
    if int(k) < 1:
        msg = f"k must be >= 1, got {k}"
        raise PartitionError(msg)
    arr = _validate_rows(X, layout)
    sc = resolve_scaling(scaling, arr)
    Z = arr if sc is None else sc.apply(arr)
    centroids, n_distinct, _ = run_kmeans(Z, int(k), seed=seed, n_init=n_init, max_iter=max_iter)
    norms = np.einsum("ij,ij->i", centroids, centroids)
    dist, nearest = nearest_centroid(Z, centroids, norms)
    counts = np.bincount(nearest, minlength=len(centroids))
    empty = int((counts == 0).sum())
    if empty:
        centroids = centroids[counts > 0]
        norms = np.einsum("ij,ij->i", centroids, centroids)
        dist, nearest = nearest_centroid(Z, centroids, norms)
        counts = np.bincount(nearest, minlength=len(centroids))
    radii = np.bincount(nearest, weights=dist, minlength=len(centroids)) / counts
    mean_sq = np.bincount(nearest, weights=dist * dist, minlength=len(centroids)) / counts
    radii_std = np.sqrt(np.clip(mean_sq - radii * radii, 0.0, None))
    stats = FitStats(
        n_train=len(arr),
        n_distinct=n_distinct,
        inertia=float(np.sum(dist * dist)),
        seed=int(seed),
        k_requested=int(k),
        k_used=len(centroids),
        n_init=int(n_init),
        max_iter=int(max_iter),
        empty_dropped=empty,
    )
    if not math.isfinite(stats.inertia):
        raise PartitionError("k-means produced a non-finite inertia")
    return Partition(
        centroids=centroids,
        radii=radii,
        member_counts=counts.astype(np.int64),
        layout=layout,
        env_id=env_id,
        fit_stats=stats,
        scaling=sc,
        radii_std=radii_std,
        meta=dict(meta or {}),
    )
