"""`rlguard simulate-data --out DIR`: our simulators' transitions in the authors' text format.

For each domain, `DIR/<domain>/w-0.7/` gets standard_transitions.txt (H = 200 clean episodes of
the shipped victim), validation.txt (1000 more, another seed: 500 calibrate, 500 are clean
test episodes, so that 1 false halt per 100 can be resolved), uniform.txt, strategic.txt,
q_attack.txt (our qvalue attack) and multiobj.txt (mo-0.7), N attacked episodes each;
`DIR/<domain>/w-0.2/` gets copies of the clean files and multiobj.txt (mo-0.2). Then
`rlguard paper-data DIR --json OUT` runs the paper's evaluation on all of it. Seeded: the same
--seed writes byte-identical files (see evaluation/export.py).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from rlguard.protocol.errors import RlguardError


def _domains(text: str) -> tuple[str, ...]:
    from rlguard.evaluation.export import DOMAIN_ORDER

    names = tuple(v.strip() for v in text.split(",") if v.strip())
    if not names:
        raise argparse.ArgumentTypeError("expected comma-separated domain names")
    bad = [n for n in names if n not in DOMAIN_ORDER]
    if bad:
        msg = f"unknown domain {bad[0]!r}; known domains: {', '.join(DOMAIN_ORDER)}"
        raise argparse.ArgumentTypeError(msg)
    return tuple(dict.fromkeys(names))


def register(subparsers: Any) -> None:
    from rlguard.evaluation.export import DEFAULT_ATTACK_EPISODES, DOMAIN_ORDER, VALIDATION_EPISODES

    p = subparsers.add_parser(
        "simulate-data",
        help="write our simulators' clean and attacked transitions in the authors' text format",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", required=True, type=Path, help="root folder of the tree to write")
    p.add_argument(
        "--domains",
        type=_domains,
        default=DOMAIN_ORDER,
        help=f"comma-separated (default {','.join(DOMAIN_ORDER)})",
    )
    p.add_argument(
        "--attack-episodes",
        type=int,
        default=DEFAULT_ATTACK_EPISODES,
        help=f"episodes per attack file (default {DEFAULT_ATTACK_EPISODES})",
    )
    p.add_argument("--clean-episodes", type=int, default=200, help="H (default the paper's 200)")
    p.add_argument("--validation-episodes", type=int, default=VALIDATION_EPISODES,
                   help=f"default {VALIDATION_EPISODES}")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument(
        "--timed-in-every-folder",
        action="store_true",
        help="also copy uniform/strategic/q_attack into w-0.2 (default: only in w-0.7)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch
    from tqdm import tqdm

    from rlguard.evaluation.export import MO_FOLDERS, export_domain

    torch.set_num_threads(1)
    for name in ("attack_episodes", "clean_episodes", "validation_episodes"):
        if getattr(args, name) < 1:
            flag = "--" + name.replace("_", "-")
            print(f"rlguard simulate-data: error: {flag} must be >= 1", file=sys.stderr)
            return 2
    if args.seed < 0:
        print("rlguard simulate-data: error: --seed must be >= 0", file=sys.stderr)
        return 2
    per_domain = (
        args.clean_episodes
        + args.validation_episodes
        + args.attack_episodes * (3 + len(MO_FOLDERS))
    )
    exports = []
    t0 = time.perf_counter()
    try:
        with tqdm(
            total=per_domain * len(args.domains),
            disable=args.quiet,
            file=sys.stderr,
            unit="ep",
            dynamic_ncols=True,
        ) as bar:
            for domain in args.domains:
                t_dom = time.perf_counter()
                exports.append(
                    (
                        export_domain(
                            domain,
                            args.out,
                            seed=args.seed,
                            clean_episodes=args.clean_episodes,
                            validation_episodes=args.validation_episodes,
                            attack_episodes=args.attack_episodes,
                            timed_in_every_folder=args.timed_in_every_folder,
                            tick=bar.update,
                            on_file=bar.set_description,
                        ),
                        time.perf_counter() - t_dom,
                    )
                )
    except (RlguardError, OSError, ValueError) as exc:
        print(f"rlguard simulate-data: error: {exc}", file=sys.stderr)
        return 2
    print(
        f"{'file':44} {'attack':9} {'seed':>4} {'ep':>4} {'rows':>7} {'attacked':>8} "
        f"{'no-op':>5} {'dropped':>7} {'reset':>5} {'true return':>11}"
    )
    for exp, seconds in exports:
        for f in exp.files:
            rel = f.path.relative_to(args.out)
            print(
                f"{rel!s:44} {f.attack:9} {f.seed:>4} {f.episodes:>4} {f.rows:>7} "
                f"{f.attacked_rows:>8} {f.zero_delta_rows:>5} {f.dropped:>7} "
                f"{f.reset_withheld:>5} {f.true_return:>11.2f}"
            )
        print(f"{exp.domain}: {seconds:.1f} s")
    print(
        "no-op: labelled rows whose perturbation changed nothing (grid, clipped at the edge); "
        "dropped: episodes dropped because the next episode would merge with them in the format; "
        "reset: reset observations the attack chose to perturb, shown unperturbed (no label "
        "slot in the format)"
    )
    print(f"wrote {args.out} in {time.perf_counter() - t0:.1f} s")
    return 0
