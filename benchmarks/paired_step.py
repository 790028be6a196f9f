"""The one-row path of this checkout against another commit's, timed in turn in one process.

Loads `monitor/kernels.py`, `monitor/conformal.py` and `monitor/detector.py` of `--base` (a
git revision) next to this checkout's (the rest of the package is this checkout's; the base
side's partitions get its own references) and times, A B A B, what
`benchmarks/run.py` times as `deployed_step_us_<partition>`: each shipped partition's deployed
detector, `DetectorStream.score_one` on 2,000 real clean rows one at a time. Each round runs
both sides over the rows, taking turns every 50 rows; it prints the median of the rounds'
ratios (base time / this checkout's) and checks both sides give the same verdicts bit for
bit. Absolute times move with the load; the ratio is the figure.

Run: `.venv/bin/python benchmarks/paired_step.py [--base main] [--rounds 15]`.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from paired_batch import base_module
from run import SHIPPED, clean_rows

from rlguard.monitor.detector import Detector, DetectorStream, Verdict
from rlguard.monitor.partition import Partition
from rlguard.services.demo import shipped_partition


@dataclass(frozen=True)
class Side:
    """One revision's detector, and its partition: `rev`'s references in it (the detector
    calls their methods)."""

    detector: type[Detector]
    references: Callable[[Partition], Partition]


def base_side(rev: str, where: Path) -> Side:
    """`Detector` and `Reference` of `rev`, with `rev`'s kernels (imported by name)."""
    kernels = ("from rlguard.monitor.kernels import", "from kernels_base import")
    base_module(rev, "monitor/kernels.py", where)
    conformal = base_module(rev, "monitor/conformal.py", where, replace=kernels)
    detector = base_module(rev, "monitor/detector.py", where, replace=kernels)

    def references(p: Partition) -> Partition:
        refs = {name: conformal.Reference(ref.edges, tuple(
            conformal.TailReference(t.sorted_scores, t.n, t.tail_scale, t.tail_fraction)
            for t in ref.parts)) for name, ref in p.references.items()}
        return replace(p, references=refs)

    return Side(detector.Detector, references)


def fields(verdict: object) -> tuple[object, ...]:
    """A verdict's fields in order, whatever its class (a dataclass before 2026-12, a named
    tuple since)."""
    return tuple(getattr(verdict, f) for f in Verdict._fields)


def paired(streams: dict[str, DetectorStream], rows: list[np.ndarray], block: int = 50
           ) -> dict[str, float]:
    """Seconds a row of each side's `score_one` over `rows`, the sides taking turns every
    `block` rows (the first side swapped every turn), so both meet the same load."""
    spent = dict.fromkeys(streams, 0.0)
    for stream in streams.values():
        stream.reset(0)
    order = list(streams)
    for turn, start in enumerate(range(0, len(rows), block)):
        part = rows[start : start + block]
        for side in (order if turn % 2 == 0 else order[::-1]):
            step = streams[side].score_one
            t0 = time.perf_counter()
            for x in part:
                step(x)
            spent[side] += time.perf_counter() - t0
    return {side: t / len(rows) for side, t in spent.items()}


def compare(name: str, sides: dict[str, Side], rounds: int, single: int) -> bool:
    partition = Partition.load(shipped_partition(name))
    rows = list(clean_rows(partition, single, seed=1))
    streams = {name: side.detector(side.references(partition)).stream()
               for name, side in sides.items()}
    got = {}
    for side, stream in streams.items():
        stream.reset(0)
        got[side] = [fields(stream.score_one(x)) for x in rows]
    same = got["base"] == got["ours"]
    times: dict[str, list[float]] = {side: [] for side in sides}
    for _ in range(rounds):
        for side, t in paired(streams, rows).items():
            times[side].append(t)
    base, ours = (np.asarray(times[s]) for s in ("base", "ours"))
    ratio = base / ours
    print(f"{name} ({partition.deployed}): same verdicts bit for bit: {same}; base "
          f"{np.median(base) * 1e6:.2f} us, this checkout {np.median(ours) * 1e6:.2f} us; "
          f"base/this median {np.median(ratio):.3f} (rounds {ratio.min():.3f} - "
          f"{ratio.max():.3f})")
    return same


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", default="main", help="the git revision to compare with")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--single", type=int, default=2000, help="rows a pass")
    parser.add_argument("--partitions", nargs="+", default=list(SHIPPED))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        sides = {"base": base_side(args.base, Path(tmp)), "ours": Side(Detector, lambda p: p)}
        ok = all([compare(name, sides, args.rounds, args.single) for name in args.partitions])
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
