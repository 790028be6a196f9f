"""`rlguard collect`: Algorithm 1's clean transitions of a policy, written as a batch file."""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path
from typing import Any

from protocol.errors import RlguardError
from simulators.domains import DOMAINS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "collect",
        help="record clean transitions of a policy (Algorithm 1) to an .npz batch",
        description="Run a policy for H attack-free episodes and save every transition"
        " <s, a, s', r> (label 0) as a transition-batch .npz, with the env's observation and"
        " action spaces. The env is one of our domains or any gymnasium id with Box or"
        " Discrete spaces.",
    )
    parser.add_argument("--env", required=True,
                        help=f"a domain ({', '.join(sorted(DOMAINS))}) or a gymnasium env id")
    parser.add_argument(
        "--policy", default=None,
        help="'victim' (the shipped agent; the default for our domains), 'random', or"
        " 'module:callable' taking an observation and returning an action (importable from"
        " the working directory)",
    )
    parser.add_argument(
        "--episodes", type=int, default=200, help="H, episodes (default: the paper's 200)"
    )
    parser.add_argument("--seed", type=int, default=0, help="env seed (default 0)")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="episode length for a gymnasium id (default: its registered limit)")
    parser.add_argument(
        "--checkpoint", type=Path, default=None, help="victim checkpoint (default: shipped)"
    )
    parser.add_argument("--out", type=Path, required=True, help="output .npz path")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    parser.set_defaults(func=run)


def load_callable(spec: str) -> Any:
    """`package.module:name` -> the object it names (a clear error if it is not there).

    The working directory is importable, as with `python -m`, so a policy next to the user's
    files is found.
    """
    if os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    module_name, _, attr = spec.partition(":")
    if not module_name or not attr:
        msg = f"policy {spec!r}: use 'random', 'victim' or 'module:callable'"
        raise RlguardError(msg)
    try:
        target = getattr(importlib.import_module(module_name), attr)
    except (ImportError, AttributeError) as exc:
        msg = f"policy {spec!r} cannot be loaded ({exc})"
        raise RlguardError(msg) from exc
    if not callable(target):
        msg = f"policy {spec!r} is not callable"
        raise RlguardError(msg)
    return target


def _collect(args: argparse.Namespace) -> Any:
    import gymnasium as gym

    from simulators.collect import collect_clean, collect_episodes, random_policy
    from simulators.domains import get_domain, make_env
    from simulators.victims import load_victim

    is_domain = args.env in DOMAINS
    policy = args.policy or ("victim" if is_domain else None)
    if policy is None:
        msg = f"--policy is needed for {args.env!r} (random or module:callable)"
        raise RlguardError(msg)
    if policy == "victim":
        if not is_domain:
            msg = f"no shipped victim for {args.env!r}: use --policy random or module:callable"
            raise RlguardError(msg)
        victim = load_victim(args.env, args.checkpoint)
        return collect_clean(victim, args.env, args.episodes, args.seed,
                             progress=not args.no_progress)
    try:
        if is_domain:
            env = make_env(args.env) if args.max_steps is None else gym.make(
                get_domain(args.env).gym_id, max_episode_steps=args.max_steps)
        else:
            env = gym.make(args.env, max_episode_steps=args.max_steps)
    except gym.error.Error as exc:
        msg = f"cannot make env {args.env!r}: {exc}"
        raise RlguardError(msg) from exc
    try:
        act = random_policy(env, args.seed) if policy == "random" else load_callable(policy)
        return collect_episodes(env, act, args.episodes, args.seed, args.env,
                                progress=not args.no_progress)
    finally:
        env.close()


def run(args: argparse.Namespace) -> int:
    import torch

    torch.set_num_threads(1)
    if args.episodes < 1:
        print("collect: --episodes must be >= 1", file=sys.stderr)
        return 2
    try:
        batch = _collect(args)
        out = batch.save(args.out)
    except (RlguardError, OSError) as exc:
        print(f"collect: {exc}", file=sys.stderr)
        return 2
    print(f"collected {len(batch)} clean transitions in {batch.n_episodes} episodes -> {out}")
    return 0
