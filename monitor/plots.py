"""PNG figures: ROC curves (Fig. 5), the elbow (Fig. 6), the distance stream Gamma^C (Fig. 4)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from monitor.elbow import ElbowPoint

__all__ = [
    "plot_distance_stream",
    "plot_elbow",
    "plot_gamma",
    "plot_roc",
    "simple_moving_average",
]


def _pyplot():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt

    return plt


def _thin(n: int, at_most: int) -> NDArray[np.int64]:
    """Indices of at most `at_most` points, always keeping both ends (drawing cost only)."""
    if n <= at_most:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, at_most).round().astype(np.int64))


def simple_moving_average(x: NDArray[np.float64], window: int) -> NDArray[np.float64]:
    """Trailing mean over the last `window` values (fewer at the start), as in Fig. 4."""
    x = np.asarray(x, dtype=np.float64)
    if window < 1:
        msg = f"window must be >= 1, got {window}"
        raise ValueError(msg)
    c = np.concatenate([[0.0], np.cumsum(x)])
    idx = np.arange(1, len(x) + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def plot_roc(
    path: Path,
    title: str,
    panels: Mapping[int, Mapping[str, tuple[NDArray[np.float64], NDArray[np.float64], float]]],
) -> Path:
    """One panel per k; one line per attack with its AUC in the legend."""
    plt = _pyplot()
    ks = sorted(panels)
    fig, axes = plt.subplots(1, len(ks), figsize=(4.2 * len(ks), 4), squeeze=False)
    for ax, k in zip(axes[0], ks, strict=True):
        for attack, (fpr, tpr, auc_value) in panels[k].items():
            keep = _thin(len(fpr), 600)
            ax.plot(fpr[keep], tpr[keep], label=f"{attack} (AUC {auc_value:.3f})")
        ax.plot([0, 1], [0, 1], color="grey", lw=0.8, ls=":")
        ax.set(xlabel="FPR", ylabel="TPR", title=f"k = {k}", xlim=(0, 1), ylim=(0, 1.02))
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_elbow(path: Path, title: str, points: Sequence[ElbowPoint]) -> Path:
    """Distortion (mean +- std over initialisations) against k, log-log where it can be."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.6))
    ks = [p.k for p in points]
    means = np.array([p.mean for p in points])
    stds = np.array([p.std for p in points])
    ax.errorbar(ks, means, yerr=stds, marker="o", capsize=3)
    ax.set_xscale("log", base=2)
    if (means > 0).all():
        ax.set_yscale("log")
    ax.set(xlabel="k", ylabel="distortion (inertia)", title=title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_gamma(
    path: Path,
    title: str,
    clean: NDArray[np.float64],
    attacked: Mapping[str, NDArray[np.float64]],
    window: int,
) -> Path:
    """Gamma^C: a clean stream, then each attack's stream from the dashed line, SMA-smoothed."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.6))
    n0 = len(clean)
    ax.plot(np.arange(n0), simple_moving_average(clean, window), color="k", label="clean")
    for name, d in attacked.items():
        stream = np.concatenate([clean, d])
        sma = simple_moving_average(stream, window)[n0:]
        ax.plot(np.arange(n0, n0 + len(d)), sma, label=name)
    ax.axvline(n0, color="grey", ls="--")
    ax.set(xlabel="time step", ylabel=f"SMA({window}) of d", title=title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_distance_stream(
    path: Path,
    title: str,
    steps: NDArray[np.int64],
    distances: NDArray[np.float64],
    thresholds: NDArray[np.float64],
    alarms: NDArray[np.bool_],
    *,
    attack_start: int | None = None,
    paper_thresholds: NDArray[np.float64] | None = None,
) -> Path:
    """A live run's Gamma^C step by step: distance, the rule's threshold, alarms, attack start."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 3.6))
    # Log scale: distances span decades; exact zeros (the grid) sit on a floor below the rest.
    positive = distances[distances > 0]
    floor = float(positive.min()) / 10 if positive.size else 1e-9
    distances = np.maximum(distances, floor)
    thresholds = np.maximum(thresholds, floor)
    if paper_thresholds is not None:
        paper_thresholds = np.maximum(paper_thresholds, floor)
    ax.plot(steps, distances, color="tab:blue", lw=0.8, label="distance to nearest centroid")
    if paper_thresholds is not None:
        ax.plot(steps, paper_thresholds, color="tab:orange", lw=0.6, alpha=0.7,
                label="paper threshold (eq. 6 radius)")
    ax.plot(steps, thresholds, color="tab:red", lw=1.0, ls="--", label="rule threshold")
    if alarms.any():
        ax.scatter(steps[alarms], distances[alarms], color="red", marker="x", zorder=3,
                   label="alarm")
    if attack_start is not None:
        ax.axvline(attack_start, color="grey", ls=":", label="attack starts")
    ax.set_yscale("log")
    ax.set(xlabel="global step", ylabel="d", title=title)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
