"""benchmarks/run.py's rounds: a ratio is taken within a round, then summarised (median judged,
min and max kept); a figure measured once a run stands as it is."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def bench() -> ModuleType:
    spec = importlib.util.spec_from_file_location("bench_run", REPO / "benchmarks" / "run.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_run"] = module  # dataclasses and annotations look the module up
    spec.loader.exec_module(module)
    return module


def _raw(bench: ModuleType, figures: dict[str, list[float]], once: dict[str, float]) -> list:
    raw = bench.Records()
    for k in range(3):
        raw.round = k
        for name, values in figures.items():
            bench.record(raw, name, values[k], "us")
    raw.round = 0
    for name, value in once.items():
        bench.record(raw, name, value, "transitions")
    return raw


def test_a_ratio_is_the_median_of_its_rounds_ratios_not_the_ratio_of_medians(
        bench: ModuleType) -> None:
    # Per round 3/1, 1/2, 2/4: the median ratio is 0.5; the medians' ratio (2/2) would be 1.
    raw = _raw(bench, {"monitor_per_s": [3.0, 1.0, 2.0], "raw_echo_per_s": [1.0, 2.0, 4.0]},
               {"lost": 0.0})
    judged = {r["name"]: r for r in bench.judge(raw)}
    ratio = judged["monitor_per_s/raw_echo_per_s"]
    assert (ratio["value"], ratio["min"], ratio["max"], ratio["runs"]) == (0.5, 0.5, 3.0, 3)
    assert ratio["target"] == ">= 0.6" and ratio["met"] is False
    lost = judged["lost"]
    assert lost["value"] == 0.0 and "min" not in lost and lost["met"] is True


def test_an_absolute_target_is_judged_on_the_median_of_its_rounds(bench: ModuleType) -> None:
    raw = _raw(bench, {"deployed_step_us_grid": [40.0, 14.0, 9.0]}, {})
    (step,) = bench.judge(raw)
    assert (step["value"], step["min"], step["max"]) == (14.0, 9.0, 40.0)
    assert step["met"] is True  # <= 15 on the median, though one round was 40


def test_summary_keeps_one_record_per_figure_with_its_spread(bench: ModuleType) -> None:
    raw = _raw(bench, {"a": [5.0, 1.0, 3.0]}, {"lost": 2.0})
    raw.append({"name": "b", "value": 7.0, "unit": "rows", "round": 0, "detector": "x/y"})
    out = {r["name"]: r for r in bench.summarize(raw)}
    assert list(out) == ["a", "lost", "b"]
    assert out["a"] == {"name": "a", "unit": "us", "value": 3.0, "min": 1.0, "max": 5.0,
                        "runs": 3}
    assert out["lost"] == {"name": "lost", "unit": "transitions", "value": 2.0}
    assert out["b"]["detector"] == "x/y" and "round" not in out["b"]
