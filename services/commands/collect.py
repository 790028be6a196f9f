"""`rlguard collect`: Algorithm 1's clean transitions of a policy, written as a batch file.

For our domains' victims, several checkpoints or epsilons record a mixture of behaviours
(every checkpoint under every epsilon, the episodes split evenly): the clean data of a
policy-independent partition. The batch records the identity of every policy that acted.
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import sys
from pathlib import Path
from typing import Any

from rlguard.protocol.errors import RlguardError
from rlguard.simulators.domains import DOMAINS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "collect",
        help="record clean transitions of a policy (Algorithm 1) to an .npz batch",
        description="Run a policy for H attack-free episodes and save every transition"
        " <s, a, s', r> (label 0) as a transition-batch .npz, with the env's observation and"
        " action spaces and the identity of the policy (the checkpoint's sha256, or --policy-name)."
        " The env is one of our domains or any gymnasium id with Box or Discrete spaces. For our"
        " victims, several --checkpoint or --epsilon values collect a mixture: each checkpoint"
        " under each epsilon (1 is random play), the episodes split evenly.",
    )
    parser.add_argument("--env", required=True,
                        help=f"a domain ({', '.join(sorted(DOMAINS))}) or a gymnasium env id")
    parser.add_argument(
        "--policy", default=None,
        help="'victim' (the shipped agent; the default for our domains), 'random',"
        " 'torch:PATH.pt' (a TorchScript module mapping an observation batch to action"
        " preferences or actions), 'sb3:PATH.zip' (a Stable-Baselines3 checkpoint of any"
        " algorithm, deterministic actions; pip install 'rlguard[sb3]'; simulators/policies.py"
        " for both), or 'module:callable' taking an observation and returning an action"
        " (importable from the working directory)",
    )
    parser.add_argument(
        "--episodes", type=int, default=200, help="H, episodes in all (default: the paper's 200)"
    )
    parser.add_argument("--seed", type=int, default=0, help="env seed (default 0)")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="episode length for a gymnasium id (default: its registered limit)")
    parser.add_argument(
        "--checkpoint", type=Path, action="append", default=None,
        help="victim checkpoint (repeatable; default: the shipped one)",
    )
    parser.add_argument(
        "--epsilon", type=float, action="append", default=None,
        help="random-action probability around each checkpoint (repeatable; default 0)",
    )
    parser.add_argument(
        "--hold", default="1",
        help="mean steps a random action is held (default 1: plain epsilon-greedy), or LOW:HIGH"
        " to draw each episode's mean log-uniformly in that range (every switching rate from"
        " chattering to long pushes)",
    )
    parser.add_argument(
        "--start-from", type=Path, action="append", default=None,
        help="batch file(s) whose visited states start the episodes, each moved by noise"
        " (repeatable; our domains' victims; default: the env's own resets)",
    )
    parser.add_argument(
        "--start-noise", type=float, default=0.5,
        help="with --start-from: Gaussian noise per state component, in units of that"
        " component's spread over the visited states (default 0.5)",
    )
    parser.add_argument(
        "--obs-noise", type=float, default=0.0, metavar="SIGMA",
        help="the deployment's expected sensor noise: Gaussian noise of this std (in the"
        " observation's units) on every observation the policy sees and the batch records"
        " (default 0; a deterministic agent in a deterministic env needs it, or its partition"
        " flags the smallest sensor noise)",
    )
    parser.add_argument(
        "--policy-name", default=None,
        help="the policy's identity to record instead of its checkpoint hash (one checkpoint)",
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
        msg = (f"policy {spec!r}: use 'random', 'victim', 'torch:PATH', 'sb3:PATH.zip' or"
               " 'module:callable'")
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

    from rlguard.simulators.collect import collect_episodes, random_policy, with_sensor_noise
    from rlguard.simulators.domains import get_domain, make_env
    from rlguard.simulators.policies import is_policy_spec, load_policy

    is_domain = args.env in DOMAINS
    policy = args.policy or ("victim" if is_domain else None)
    if policy is None:
        msg = (f"--policy is needed for {args.env!r} (random, torch:PATH, sb3:PATH.zip or"
               " module:callable)")
        raise RlguardError(msg)
    if policy == "victim":
        if not is_domain:
            msg = f"no shipped victim for {args.env!r}: use --policy random or module:callable"
            raise RlguardError(msg)
        return _collect_victims(args)
    if args.checkpoint or args.epsilon or args.start_from:
        msg = ("--checkpoint, --epsilon and --start-from are for our domains' victims"
               " (--policy victim)")
        raise RlguardError(msg)
    if policy != "random" and args.hold.high > 1.0:
        msg = "--hold is for random actions: --policy random or our domains' victims"
        raise RlguardError(msg)
    try:
        if is_domain:
            env = make_env(args.env) if args.max_steps is None else gym.make(
                get_domain(args.env).gym_id, max_episode_steps=args.max_steps)
        else:
            env = gym.make(args.env, max_episode_steps=args.max_steps)
    except gym.error.Error as exc:
        msg = f"cannot make env {args.env!r}: {exc}"
        raise RlguardError(msg) from exc
    env = with_sensor_noise(env, args.obs_noise, args.seed)
    try:
        identity = args.policy_name
        if policy == "random":
            held = random_policy(env, args.seed, args.hold)
            act, begin = held, held.begin_episode
        elif is_policy_spec(policy):
            act, begin = load_policy(policy, args.env, env.observation_space,
                                     env.action_space), None
            identity = identity or getattr(act, "identity", None)
        else:
            act, begin = load_callable(policy), None
        return collect_episodes(env, act, args.episodes, args.seed, args.env,
                                progress=not args.no_progress, begin_episode=begin,
                                identity=identity)
    finally:
        env.close()


def _collect_victims(args: argparse.Namespace) -> Any:
    """Our victims: one checkpoint greedy, or a mixture over checkpoints and epsilons."""
    from rlguard.simulators.collect import (
        Behaviour,
        EpsilonGreedy,
        PerturbedStarts,
        collect_mixture,
    )
    from rlguard.simulators.victims import load_victim, policy_identity

    hold = args.hold
    visited = _visited_states(args)
    behaviours = []
    checkpoints, epsilons = _behaviour_axes(args)
    n_parts = len(checkpoints) * len(epsilons)
    for path in checkpoints:
        victim = load_victim(args.env, path)
        base = args.policy_name or policy_identity(args.env, path)
        for eps in epsilons:
            part = len(behaviours)
            episodes = args.episodes // n_parts + (part < args.episodes % n_parts)
            policy = victim if eps == 0.0 else EpsilonGreedy(victim, eps, args.seed + part,
                                                             hold)
            held = f",hold={hold.label}" if hold.high > 1.0 else ""
            identity = base if eps == 0.0 else f"{base}@epsilon={eps:g}{held}"
            starts = None if visited is None else PerturbedStarts(
                args.env, visited, args.start_noise, args.seed + part)
            behaviours.append(Behaviour(identity, policy, episodes, starts))
    return collect_mixture(behaviours, args.env, args.seed, progress=not args.no_progress,
                           obs_noise=args.obs_noise)


def _visited_states(args: argparse.Namespace) -> Any:
    """The s rows of the --start-from batches (of this domain), or None without any."""
    if not args.start_from:
        return None
    import numpy as np

    from rlguard.protocol.batch import TransitionBatch
    from rlguard.simulators.domains import get_domain

    rows = []
    for path in args.start_from:
        batch = TransitionBatch.load(path)
        if batch.domain != get_domain(args.env).name:
            msg = f"--start-from {path} holds {batch.domain!r} transitions, not {args.env!r}"
            raise RlguardError(msg)
        rows.append(batch.s)
    return np.vstack(rows)


def _behaviour_axes(args: argparse.Namespace) -> tuple[list[Path | None], list[float]]:
    return list(args.checkpoint or [None]), list(args.epsilon or [0.0])


def run(args: argparse.Namespace) -> int:
    import torch

    from rlguard.simulators.collect import HoldTime

    torch.set_num_threads(1)
    try:
        args.hold = HoldTime.parse(args.hold)
    except RlguardError as exc:
        print(f"collect: {exc}", file=sys.stderr)
        return 2
    checkpoints, epsilons = _behaviour_axes(args)
    n_parts = len(checkpoints) * len(epsilons)
    if args.episodes < n_parts:
        print(f"collect: --episodes must be >= {n_parts} (one per behaviour)", file=sys.stderr)
        return 2
    if args.policy_name is not None and (len(checkpoints) > 1 or not args.policy_name.strip()):
        print("collect: --policy-name names one policy: give one --checkpoint at most",
              file=sys.stderr)
        return 2
    if any(not 0.0 <= e <= 1.0 for e in epsilons) or not args.start_noise >= 0.0:
        print("collect: --epsilon must be in [0, 1] and --start-noise >= 0", file=sys.stderr)
        return 2
    if not (math.isfinite(args.obs_noise) and args.obs_noise >= 0.0):
        print("collect: --obs-noise must be finite and >= 0", file=sys.stderr)
        return 2
    try:
        batch = _collect(args)
        out = batch.save(args.out)
    except (RlguardError, OSError) as exc:
        print(f"collect: {exc}", file=sys.stderr)
        return 2
    noise = f" under sensor noise {args.obs_noise:g}" if args.obs_noise else ""
    print(f"collected {len(batch)} clean transitions in {batch.n_episodes} episodes{noise}"
          f" -> {out}")
    for identity in batch.policies:
        print(f"  policy {identity}")
    return 0
