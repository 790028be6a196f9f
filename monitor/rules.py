"""Alarm rules: per-step evidence e_t = -log p_t in, one statistic per step out.

Every rule has one online interface, `reset()` at an episode start and `update(e) -> statistic`
per step, and a batch form `run(e, episodes)` that gives bit-identical statistics (it either
calls `update` or repeats its arithmetic in the same order). An episode halts at the first
step whose statistic exceeds the rule's calibrated threshold.

On clean data e is about Exp(1) (mean 1), whatever the score, so one allowance fits every score:

- `step`: e_t itself; one surprising transition halts (a single-step p-value threshold). With
  the centroid score this is the global threshold on Gamma^C calibrated per clean episode.
- `window`: the mean of e over the last `window` steps, the missing steps at an episode start
  counted at the clean mean 1. Subtle but persistent perturbations add up.
- `cusum`: S_t = max(0, S_{t-1} + e_t - 1 - allowance) (Page 1954).
- `page-hinkley`: m_t = m_{t-1} + e_t - ebar_t - allowance with ebar_t the episode's running
  mean started from 1 with `prior_weight` pseudo-steps; statistic m_t - min(m).
- `paper`: eq. 6 on the centroid distance, d - beta_j (threshold 0, not calibrated); it sees
  the distance and the nearest cluster's radius, not evidence. The paper's rule, a baseline.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections import deque
from typing import Any, ClassVar

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rlguard.monitor.errors import MonitorError

__all__ = [
    "RULES",
    "CusumRule",
    "PageHinkleyRule",
    "PaperRule",
    "Rule",
    "StepRule",
    "WindowRule",
    "make_rule",
]

_CLEAN_MEAN = 1.0  # E[-log p] for a continuous p-value under the clean distribution


def _non_negative(value: float, what: str) -> float:
    """A finite parameter >= 0: a NaN allowance would silently keep the statistic at 0."""
    v = float(value)
    if not (math.isfinite(v) and v >= 0.0):
        msg = f"{what} must be finite and >= 0, got {value}"
        raise MonitorError(msg)
    return v


def _finite(value: Any, what: str) -> float:
    """A restored number: finite, a float or an int (never a bool or a string)."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        msg = f"a rule state's {what} must be a finite number, got {value!r}"
        raise MonitorError(msg)
    return float(value)


class Rule(ABC):
    """An online statistic over one episode's per-step values."""

    name: ClassVar[str]
    #: Whether the rule reads evidence (-log p) or the paper's d - beta_j.
    reads_evidence: ClassVar[bool] = True

    def __init__(self) -> None:
        self.statistic = 0.0
        self.reset()

    @abstractmethod
    def reset(self) -> None: ...

    @abstractmethod
    def update(self, value: float) -> float: ...

    def params(self) -> dict[str, Any]:
        return {}

    @property
    def memory(self) -> float:
        """How many of the latest per-step values the statistic reads (inf: all since the
        episode began)."""
        return math.inf

    def state(self) -> dict[str, float | int | list[float]]:
        """Everything `update` reads, as plain numbers: a successor resumes from it exactly."""
        return {"statistic": self.statistic}

    def restore(self, state: dict[str, Any]) -> None:
        """Continue from `state()` of a rule of the same label (floats round-trip exactly)."""
        names = set(self.state())
        if set(state) != names:
            msg = f"a {self.label} state has {sorted(names)}, got {sorted(state)}"
            raise MonitorError(msg)
        self._restore(state)

    def _restore(self, state: dict[str, Any]) -> None:
        self.statistic = _finite(state["statistic"], "statistic")

    @property
    def label(self) -> str:
        """The rule with its parameters, as in a detector name (`window-8`)."""
        values = list(self.params().values())
        return self.name if not values else f"{self.name}-{'-'.join(f'{v:g}' for v in values)}"

    def run(self, values: ArrayLike, episodes: ArrayLike) -> NDArray[np.float64]:
        """The statistic at every row of a recorded stream, reset at each new episode."""
        v = np.asarray(values, dtype=np.float64).ravel()
        ep = np.asarray(episodes).ravel()
        if ep.shape != v.shape:
            msg = f"{v.size} values but {ep.size} episode indices"
            raise MonitorError(msg)
        out = np.empty(v.size, dtype=np.float64)
        prev = None
        for i, (vi, ei) in enumerate(zip(v.tolist(), ep.tolist(), strict=True)):
            if ei != prev:
                self.reset()
                prev = ei
            out[i] = self.update(vi)
        self.reset()
        return out


class StepRule(Rule):
    name = "step"

    @property
    def memory(self) -> float:
        return 1.0

    def reset(self) -> None:
        self.statistic = 0.0

    def update(self, value: float) -> float:
        self.statistic = value
        return value

    def run(self, values: ArrayLike, episodes: ArrayLike) -> NDArray[np.float64]:
        v = np.asarray(values, dtype=np.float64).ravel()
        if np.asarray(episodes).ravel().shape != v.shape:
            msg = f"{v.size} values but {np.asarray(episodes).size} episode indices"
            raise MonitorError(msg)
        return v.copy()


class WindowRule(Rule):
    name = "window"

    def __init__(self, window: int = 8) -> None:
        if int(window) < 1:
            msg = f"window must be >= 1, got {window}"
            raise MonitorError(msg)
        self.window = int(window)
        super().__init__()

    def params(self) -> dict[str, Any]:
        return {"window": self.window}

    @property
    def memory(self) -> float:
        return float(self.window)

    def reset(self) -> None:
        self._recent: deque[float] = deque([_CLEAN_MEAN] * self.window, maxlen=self.window)
        self.statistic = 0.0

    def state(self) -> dict[str, float | int | list[float]]:
        return {"statistic": self.statistic, "recent": list(self._recent)}

    def _restore(self, state: dict[str, Any]) -> None:
        recent = state["recent"]
        if not isinstance(recent, list) or len(recent) != self.window:
            msg = f"a {self.label} state needs {self.window} recent values"
            raise MonitorError(msg)
        self._recent = deque([_finite(x, "recent value") for x in recent], maxlen=self.window)
        self.statistic = _finite(state["statistic"], "statistic")

    def update(self, value: float) -> float:
        self._recent.append(value)
        acc = 0.0
        for x in self._recent:  # oldest first: the batch form sums in the same order
            acc += x
        self.statistic = acc / self.window
        return self.statistic

    def run(self, values: ArrayLike, episodes: ArrayLike) -> NDArray[np.float64]:
        v = np.asarray(values, dtype=np.float64).ravel()
        ep = np.asarray(episodes).ravel()
        if ep.shape != v.shape:
            msg = f"{v.size} values but {ep.size} episode indices"
            raise MonitorError(msg)
        n = v.size
        if n == 0:
            return np.zeros(0)
        starts = np.flatnonzero(np.r_[True, ep[1:] != ep[:-1]])
        position = np.arange(n) - np.repeat(starts, np.diff(np.r_[starts, n]))
        acc = np.zeros(n)
        for lag in range(self.window - 1, -1, -1):  # oldest first, like the deque
            shifted = np.full(n, _CLEAN_MEAN)
            if lag < n:
                shifted[lag:] = v[: n - lag]
            acc = acc + np.where(position >= lag, shifted, _CLEAN_MEAN)
        return acc / self.window


class CusumRule(Rule):
    name = "cusum"

    def __init__(self, allowance: float = 1.0) -> None:
        self.allowance = _non_negative(allowance, "cusum allowance")
        super().__init__()

    def params(self) -> dict[str, Any]:
        return {"allowance": self.allowance}

    def reset(self) -> None:
        self.statistic = 0.0

    def update(self, value: float) -> float:
        self.statistic = max(0.0, self.statistic + value - _CLEAN_MEAN - self.allowance)
        return self.statistic


class PageHinkleyRule(Rule):
    name = "page-hinkley"

    def __init__(self, allowance: float = 1.0, prior_weight: float = 20.0) -> None:
        self.allowance = _non_negative(allowance, "page-hinkley allowance")
        self.prior_weight = _non_negative(prior_weight, "page-hinkley prior weight")
        super().__init__()

    def params(self) -> dict[str, Any]:
        return {"allowance": self.allowance}

    def reset(self) -> None:
        self.statistic = 0.0
        self._n = 0
        self._sum = 0.0
        self._m = 0.0
        self._min_m = 0.0

    def state(self) -> dict[str, float | int | list[float]]:
        return {"statistic": self.statistic, "n": self._n, "sum": self._sum, "m": self._m,
                "min_m": self._min_m}

    def _restore(self, state: dict[str, Any]) -> None:
        n = state["n"]
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            msg = f"a {self.label} state's step count must be an int >= 0, got {n!r}"
            raise MonitorError(msg)
        self._n = n
        self._sum = _finite(state["sum"], "sum")
        self._m = _finite(state["m"], "m")
        self._min_m = _finite(state["min_m"], "min_m")
        self.statistic = _finite(state["statistic"], "statistic")

    def update(self, value: float) -> float:
        self._n += 1
        self._sum += value
        mean = (self.prior_weight * _CLEAN_MEAN + self._sum) / (self.prior_weight + self._n)
        self._m += value - mean - self.allowance
        self._min_m = min(self._min_m, self._m)
        self.statistic = self._m - self._min_m
        return self.statistic


class PaperRule(StepRule):
    """Eq. 6: the value fed is d - beta_j; the threshold is 0."""

    name = "paper"
    reads_evidence = False


RULES: dict[str, type[Rule]] = {
    cls.name: cls for cls in (StepRule, WindowRule, CusumRule, PageHinkleyRule, PaperRule)
}


def make_rule(label: str) -> Rule:
    """A rule from its label: `step`, `window-8`, `cusum-1`, `page-hinkley-1`, `paper`."""
    for name in sorted(RULES, key=len, reverse=True):
        if label == name or label.startswith(name + "-"):
            rest = label[len(name) + 1 :]
            cls = RULES[name]
            try:
                if label == name:
                    return cls()
                if cls is WindowRule:
                    return WindowRule(int(rest))
                if cls in (CusumRule, PageHinkleyRule):
                    return cls(float(rest))
            except ValueError:
                break
            break
    known = ", ".join(["step", "window-<steps>", "cusum-<allowance>",
                       "page-hinkley-<allowance>", "paper"])
    msg = f"unknown rule {label!r}: rules are {known}"
    raise MonitorError(msg)
