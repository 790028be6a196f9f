"""The batch path of this checkout against another commit's, timed in turn in one process.

Loads `monitor/kernels.py` and `services/nodes/monitor_node.py` of `--base` (a git revision)
next to this checkout's (the rest of the package is this checkout's) and runs, A B A B:
`Detector.score_episodes` on 20,000 rows with either side's `dynamics_rows`, and either side's
monitor node (with its kernel) on blocks of 64 rows, `handle` on the benchmark's payloads
(`benchmarks/run.py`) through a bus that drops what it is given. Each round times both; it
prints the median of the rounds' ratios (base time / this checkout's), and checks both sides
give the same scores and statistics bit for bit. Absolute times move with the load; the ratio
is the figure.

Run: `.venv/bin/python benchmarks/paired_batch.py [--base main] [--rounds 7]`.
"""

from __future__ import annotations

import argparse
import importlib.util
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import msgpack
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


def base_module(rev: str, source: str, where: Path,
                replace: tuple[str, str] | None = None) -> ModuleType:
    """The file `source` at `rev`, imported as a module of its own (`replace`: an (old, new)
    pair of its text first, e.g. to import another base module)."""
    text = subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{source}"],
                          check=True, capture_output=True, text=True).stdout
    if replace is not None:
        text = text.replace(*replace)
    name = Path(source).stem + "_base"
    path = where / f"{name}.py"
    path.write_text(text)
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@dataclass(frozen=True)
class Side:
    """One revision's batch kernel and monitor node."""

    kernel: Callable[..., None]
    node: type[MonitorNode]


def paired(rounds: int, sides: dict[str, Side],
           work: Callable[[str], None]) -> dict[str, list[float]]:
    """Seconds of `work(side)` with each side's kernel in turn, `rounds` times (the order
    swapped every round, so neither side always runs first)."""
    times: dict[str, list[float]] = {name: [] for name in sides}
    for k in range(rounds):
        for name in (list(sides) if k % 2 == 0 else list(sides)[::-1]):
            scores.dynamics_rows = sides[name].kernel  # what DynamicsScore.score calls
            t0 = time.perf_counter()
            work(name)
            times[name].append(time.perf_counter() - t0)
    return times


def report(what: str, times: dict[str, list[float]], rows: int) -> None:
    base, ours = (np.asarray(times[n]) for n in ("base", "ours"))
    ratio = base / ours
    print(f"{what}: base {np.median(base) / rows * 1e6:.2f} us/row, this checkout "
          f"{np.median(ours) / rows * 1e6:.2f} us/row; base/this median {np.median(ratio):.3f} "
          f"(rounds {ratio.min():.3f} - {ratio.max():.3f})")


def compare(name: str, sides: dict[str, Side], rounds: int) -> bool:
    """One shipped partition: the same bits from both sides, then the two paired timings."""
    path = shipped_partition(name)
    partition = Partition.load(path)
    det = Detector(partition)
    X = clean_rows(partition, 20_000, seed=1)
    ep = np.repeat(np.arange(20), 1000)
    key = Keys("bench").perceived_stream
    checked = block_payloads(partition, "bench", 6400, 64, session="checked")
    got = {}
    for side_name, side in sides.items():
        scores.dynamics_rows = side.kernel
        node = side.node(MonitorNodeSettings(run_id="bench", partition=path), CapturingBus(),
                         partition)  # type: ignore[arg-type]
        for b in checked:
            node.handle(Delivery("stream", key, b))
        published = node.bus.sent  # type: ignore[attr-defined]
        got[side_name] = (det.score_episodes(X, ep).steps.score.tobytes(), published)
    same = got["base"] == got["ours"]
    print(f"{name} ({det.name}): the same scores and published blocks bit for bit: {same}")
    if not same:
        return False
    report("  score_episodes, 20,000 rows",
           paired(rounds, sides, lambda _: det.score_episodes(X, ep)), len(X))

    def node_pass(side: Side, i: int) -> tuple[MonitorNode, list[Delivery]]:
        """A node of its own (its lane table holds 4 sessions of 64), warmed on another
        session, and the pass's blocks: a monitor scores a (session, step) once."""
        node = side.node(MonitorNodeSettings(run_id="bench", partition=path), DroppingBus(),
                         partition)  # type: ignore[arg-type]
        for b in block_payloads(partition, "bench", 1280, 64, session=f"warm-{i}"):
            node.handle(Delivery("stream", key, b))
        return node, [Delivery("stream", key, b) for b in
                      block_payloads(partition, "bench", 12_800, 64, session=f"pass-{i}")]

    passes = {n: iter([node_pass(side, i) for i in range(rounds)]) for n, side in sides.items()}

    def blocks(side: str) -> None:
        node, deliveries = next(passes[side])
        for d in deliveries:
            node.handle(d)

    report("  monitor node, blocks of 64", paired(rounds, sides, blocks), 12_800)
    return True


class CapturingBus(DroppingBus):
    """Keeps what the node publishes raw (its score blocks) but the time it was made at, to
    compare the two sides."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, dict[str, Any]]] = []

    def publish_raw(self, key: str, payload: bytes) -> None:
        fields = msgpack.unpackb(payload)
        fields.pop("timestamp")
        self.sent.append((key, fields))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", default="main", help="the git revision to compare with")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--partitions", nargs="+", default=["acrobot", "acrobot-any",
                                                             "cartpole"])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        where = Path(tmp)
        base = Side(base_module(args.base, "monitor/kernels.py", where).dynamics_rows,
                    base_module(args.base, "services/nodes/monitor_node.py", where).MonitorNode)
        sides = {"base": base, "ours": Side(scores.dynamics_rows, MonitorNode)}
        ok = all([compare(name, sides, args.rounds) for name in args.partitions])
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
