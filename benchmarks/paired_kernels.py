"""The batched dynamics kernel of this checkout against another commit's, timed in turn.

Loads `monitor/kernels.py` of `--base` (a git revision) next to this checkout's and swaps
`dynamics_rows` between them in one process, A B A B, on the paths that use it: the monitor
node's `handle` on blocks of 64 rows (the benchmark's payloads, `benchmarks/run.py`, through a
bus that drops what it is given) and `Detector.score_episodes` on 20,000 rows. Each round
times both; it prints the median of the rounds' ratios (base time / this checkout's), and
checks both give the same bits. Absolute times move with the load; the ratio is the figure.

Run: `.venv/bin/python benchmarks/paired_kernels.py [--base main] [--rounds 7]`.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from profile_node import DroppingBus
from run import block_payloads, clean_rows

from rlguard.monitor import scores
from rlguard.monitor.detector import Detector
from rlguard.monitor.partition import Partition
from rlguard.protocol import Keys
from rlguard.services.bus import Delivery
from rlguard.services.demo import shipped_partition
from rlguard.services.nodes.monitor_node import MonitorNode
from rlguard.services.settings import MonitorNodeSettings

ROOT = Path(__file__).resolve().parents[1]


def base_kernels(rev: str, where: Path) -> ModuleType:
    """`monitor/kernels.py` at `rev`, imported as a module of its own."""
    text = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:monitor/kernels.py"],
                          check=True, capture_output=True, text=True).stdout
    path = where / "kernels_base.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location("kernels_base", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def paired(rounds: int, kernels: dict[str, Callable[..., None]],
           work: Callable[[int], None]) -> dict[str, list[float]]:
    """Seconds of `work(round)` with each kernel in turn, `rounds` times (the order swapped
    every round, so neither side always runs first)."""
    times: dict[str, list[float]] = {name: [] for name in kernels}
    for k in range(rounds):
        order = list(kernels) if k % 2 == 0 else list(kernels)[::-1]
        for name in order:
            scores.dynamics_rows = kernels[name]  # what DynamicsScore.score calls
            t0 = time.perf_counter()
            work(k)
            times[name].append(time.perf_counter() - t0)
    return times


def report(what: str, times: dict[str, list[float]], rows: int) -> None:
    base, ours = (np.asarray(times[n]) for n in ("base", "ours"))
    ratio = base / ours
    print(f"{what}: base {np.median(base) / rows * 1e6:.2f} us/row, this checkout "
          f"{np.median(ours) / rows * 1e6:.2f} us/row; base/this median {np.median(ratio):.3f} "
          f"(rounds {ratio.min():.3f} - {ratio.max():.3f})")


def compare(name: str, kernels: dict[str, Callable[..., None]], rounds: int) -> bool:
    """One shipped partition: the same bits from both, then the two paired timings."""
    path = shipped_partition(name)
    partition = Partition.load(path)
    det = Detector(partition)
    X = clean_rows(partition, 20_000, seed=1)
    ep = np.repeat(np.arange(20), 1000)
    got = {}
    for side, kernel in kernels.items():
        scores.dynamics_rows = kernel
        got[side] = det.score_episodes(X, ep).steps.score.tobytes()
    same = got["base"] == got["ours"]
    print(f"{name} ({det.name}): the same scores bit for bit: {same}")
    if not same:
        return False
    report("  score_episodes, 20,000 rows",
           paired(rounds, kernels, lambda _: det.score_episodes(X, ep)), len(X))
    key = Keys("bench").perceived_stream

    def node_pass(i: int) -> tuple[MonitorNode, list[Delivery]]:
        """A node of its own (its lane table holds 4 sessions of 64), warmed on another
        session, and the pass's blocks: a monitor scores a (session, step) once."""
        node = MonitorNode(MonitorNodeSettings(run_id="bench", partition=path),
                           DroppingBus(), partition)  # type: ignore[arg-type]
        for b in block_payloads(partition, "bench", 1280, 64, session=f"warm-{i}"):
            node.handle(Delivery("stream", key, b))
        return node, [Delivery("stream", key, b) for b in
                      block_payloads(partition, "bench", 12_800, 64, session=f"pass-{i}")]

    passes = iter([node_pass(i) for i in range(2 * rounds)])

    def blocks(_: int) -> None:
        node, deliveries = next(passes)
        for d in deliveries:
            node.handle(d)

    report("  monitor node, blocks of 64", paired(rounds, kernels, blocks), 12_800)
    return True


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", default="main", help="the git revision to compare with")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--partitions", nargs="+", default=["acrobot", "acrobot-any",
                                                             "cartpole"])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        kernels = {"base": base_kernels(args.base, Path(tmp)).dynamics_rows,
                   "ours": scores.dynamics_rows}
        ok = all([compare(name, kernels, args.rounds) for name in args.partitions])
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
