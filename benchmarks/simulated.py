"""The default evaluation on our four simulators (issue #16's first judged row), in one command.

    rlguard simulate-data --out DIR --validation-episodes 400
    rlguard paper-data DIR --json OUT --elbow-runs 0 --no-state-baseline

`simulate-data` writes, per domain, 200 clean fit episodes of the shipped victim, 400 validation
episodes (200 calibrate, 200 are fresh clean test episodes) and 100 episodes per attack, in the
authors' text format; `paper-data` fits each folder as `rlguard fit` does and scores the test
episodes and every attack file with every calibrated detector (docs/evaluation.md).

    python benchmarks/simulated.py --json out/simulated.json
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", type=Path, required=True)
    parser.add_argument("--validation-episodes", type=int, default=400)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rlguard = [sys.executable, "-m", "rlguard"]
    with tempfile.TemporaryDirectory() as tmp:
        tree = Path(tmp) / "simulated"
        subprocess.run([*rlguard, "simulate-data", "--out", str(tree), "--validation-episodes",
                        str(args.validation_episodes), "--seed", str(args.seed), "--quiet"],
                       check=True)
        subprocess.run([*rlguard, "paper-data", str(tree), "--json", str(args.json),
                        "--elbow-runs", "0", "--no-state-baseline"], check=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
