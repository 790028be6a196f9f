"""PNG figures: ROC curves (Fig. 5), the elbow (Fig. 6), the distance stream Gamma^C (Fig. 4)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from rlguard.evaluation.elbow import ElbowPoint

__all__ = [
    "plot_detector_stream",
    "plot_elbow",
    "plot_gamma",
    "plot_recovery",
    "plot_roc",
    "simple_moving_average",
]


def _pyplot():  # type: ignore[no-untyped-def]
    import matplotlib

    matplotlib.use("Agg")  # files only, never a window
    import matplotlib.pyplot as plt

    return plt


def _save(plt: Any, fig: Any, path: Path) -> Path:
    """Lay out, write the PNG (creating its folder) and free the figure."""
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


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
    return _save(plt, fig, path)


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
    return _save(plt, fig, path)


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
    return _save(plt, fig, path)


def plot_detector_stream(
    path: Path,
    title: str,
    steps: NDArray[np.int64],
    columns: Mapping[str, NDArray[np.float64]],
    alarms: NDArray[np.bool_],
    attacked: NDArray[np.bool_],
    *,
    detector: str,
) -> Path:
    """A live run step by step: the paper's view (distance vs eq. 6 radius) above, the
    detector's per-step evidence and its statistic against the threshold below; attacked
    steps shaded, alarms marked."""
    plt = _pyplot()
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(9, 5.6), sharex=True)
    for ax in (top, bottom):
        _shade(ax, steps, attacked)
    dist = columns["distance"]
    positive = dist[dist > 0]
    floor = float(positive.min()) / 10 if positive.size else 1e-9  # the grid's exact zeros
    top.plot(steps, np.maximum(dist, floor), color="tab:blue", lw=0.7,
             label="distance to nearest centroid")
    top.plot(steps, np.maximum(columns["radius"], floor), color="tab:orange", lw=0.6, alpha=0.8,
             label="eq. 6 radius (paper rule)")
    top.set_yscale("log")
    top.set(ylabel="d", title=title)
    top.legend(fontsize=7, loc="upper left")
    bottom.plot(steps, columns["evidence"], color="tab:grey", lw=0.5, alpha=0.8,
                label="per-step evidence -log p")
    bottom.plot(steps, columns["statistic"], color="tab:green", lw=1.0,
                label=f"{detector} statistic")
    bottom.plot(steps, columns["threshold"], color="tab:red", lw=1.0, ls="--",
                label="calibrated threshold")
    high = max(float(np.max(columns["threshold"])) * 4, 1.0)
    top_y = min(high, float(np.max(columns["statistic"])) * 1.1 + 1)
    if alarms.any():  # an alarm far above the threshold is drawn at the top edge
        bottom.scatter(steps[alarms], np.minimum(columns["statistic"][alarms], 0.97 * top_y),
                       color="red", marker="x", zorder=3, label="alarm (halt)")
    bottom.set_ylim(0, top_y)
    bottom.set(xlabel="global step", ylabel="evidence")
    bottom.legend(fontsize=7, loc="upper left")
    return _save(plt, fig, path)


def _shade(ax: Any, steps: NDArray[np.int64], attacked: NDArray[np.bool_]) -> None:
    """Grey spans over runs of attacked steps (one legend entry)."""
    if not attacked.any():
        return
    edges = np.flatnonzero(np.diff(np.r_[0, attacked.astype(np.int8), 0]))
    for i, (lo, hi) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        ax.axvspan(steps[lo] - 0.5, steps[hi - 1] + 0.5, color="0.85", lw=0,
                   label="attacked steps" if i == 0 else None)


def plot_recovery(records: Sequence[Mapping[str, Any]], path: Path) -> Path:
    """Per domain, each attacked episode's recovered return minus its paired clean return
    against the steps it was attacked (one colour an attack): where the reconstruction stops
    keeping up, the points fall below 0."""
    plt = _pyplot()
    domains = list(dict.fromkeys(str(r["domain"]) for r in records))
    fig, axes = plt.subplots(1, len(domains), figsize=(4.2 * len(domains), 3.6), squeeze=False)
    for ax, domain in zip(axes[0], domains, strict=True):
        for rec in (r for r in records if r["domain"] == domain):
            eps = rec["per_episode"]
            # Crosses: the adaptive (detector-aware) attacks, beside the paper's circles.
            ax.scatter([e["attacked"] for e in eps], [e["recovered"] - e["clean"] for e in eps],
                       s=12, alpha=0.7, label=str(rec["attack"]),
                       marker="x" if rec.get("adaptive") else "o")
        ax.axhline(0.0, color="black", linewidth=0.8)
        ax.set_title(domain)
        ax.set_xlabel("attacked steps in the episode")
        ax.set_ylabel("recovered - clean return")
        ax.legend(fontsize=7)
    return _save(plt, fig, path)
