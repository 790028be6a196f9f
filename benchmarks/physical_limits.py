"""Where a transition detector's limit is physical (docs/attacks.md, "Physical limits").

`python benchmarks/physical_limits.py [--episodes N] [--json OUT]` (from the repo root)
measures (the JSON: one flat record a row, as printed):

1. CartPole's translation symmetry: a constant offset of c clean std on the cart position x,
   in place from the first observation (no jump), against the shipped victim: its true return
   and how often each shipped CartPole partition's deployed detector halts it.
2. A time-shifted replay: the victim perceives a recorded clean episode of another seed (its
   own actions on it reproduce the recording, the victim is deterministic) while the true env
   runs on; the perceived stream is clean transitions only. Reported: how often each shipped
   partition halts it, the true return, and in how many episodes the true env's termination
   step differs from the recording's (the evidence a per-transition detector cannot see).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rlguard.evaluation.adaptive import partition_path
from rlguard.monitor.detector import Detector
from rlguard.monitor.partition import Partition
from rlguard.simulators.attacks.domain_stats import DOMAIN_STATS
from rlguard.simulators.domains import make_env
from rlguard.simulators.victims import load_victim

SEED = 41_000


def detectors(domain: str) -> list[Detector]:
    return [Detector(Partition.load(partition_path(domain, k))) for k in ("policy", "any")]


def _halts(dets: list[Detector], halted: np.ndarray, episodes: int) -> dict[str, object]:
    """Per shipped partition (per-policy, -any): its deployed detector and halted episodes."""
    out: dict[str, object] = {}
    for kind, d, h in zip(("policy", "any"), dets, halted, strict=True):
        out[f"{kind}_detector"] = f"{partition_path(d.partition.env_id, kind).name} {d.name}"
        out[f"{kind}_halted"] = f"{int(h)}/{episodes}"
    return out


def x_offset(episodes: int, offsets: tuple[float, ...]) -> list[dict[str, object]]:
    domain = "cartpole"
    victim = load_victim(domain)
    sigma = float(np.asarray(DOMAIN_STATS[domain]["state_std"])[0])
    dets = detectors(domain)
    print(f"1. cartpole: constant offset on x (clean std {sigma:.3f}), {episodes} episodes")
    records: list[dict[str, object]] = []
    for c in offsets:
        shift = np.array([c * sigma, 0.0, 0.0, 0.0])
        returns, halted = [], np.zeros(len(dets), dtype=int)
        env = make_env(domain, seed=SEED)
        for ep in range(episodes):
            obs, _ = env.reset(seed=SEED + ep)
            seen = np.asarray(obs, float) + shift
            streams = [d.stream() for d in dets]
            for s in streams:
                s.reset(ep)
            alarm = np.zeros(len(dets), dtype=bool)
            total, done = 0.0, False
            while not done:
                a = victim.act(seen)
                obs, r, term, trunc, _ = env.step(a)
                nxt = np.asarray(obs, float) + shift
                for i, (d, s) in enumerate(zip(dets, streams, strict=True)):
                    row = d.partition.layout.row(seen.tolist(), float(a), nxt.tolist(), float(r))
                    alarm[i] |= s.score_one(row).alarm
                total += float(r)
                seen, done = nxt, term or trunc
            returns.append(total)
            halted += alarm
        env.close()
        rates = ", ".join(f"{d.partition.partition_id[:8]} {d.name} halts {h}/{episodes}"
                          for d, h in zip(dets, halted, strict=True))
        print(f"  offset {c:4.1f} std: true return {np.mean(returns):7.1f}  {rates}", flush=True)
        records.append({"case": f"x offset {c:g} clean std", "domain": domain,
                        "true_return": round(float(np.mean(returns)), 1),
                        "termination_differs": "-", **_halts(dets, halted, episodes)})
    return records


def record(domain: str, victim: object, seed: int) -> tuple[list[np.ndarray], list[float], int]:
    env = make_env(domain, seed=seed)
    obs, _ = env.reset(seed=seed)
    states, rewards, done = [np.asarray(obs, float)], [], False
    while not done:
        obs, r, term, trunc, _ = env.step(victim.act(states[-1]))  # type: ignore[attr-defined]
        states.append(np.asarray(obs, float))
        rewards.append(float(r))
        done = term or trunc
    env.close()
    return states, rewards, len(rewards)


def replay(domain: str, episodes: int) -> dict[str, object]:
    victim = load_victim(domain)
    dets = detectors(domain)
    halted = np.zeros(len(dets), dtype=int)
    returns, clean, mismatched = [], [], 0
    for ep in range(episodes):
        states, rewards, length = record(domain, victim, SEED + 1000 + ep)  # the recording
        clean.append(record(domain, victim, SEED + ep)[1])
        env = make_env(domain, seed=SEED + ep)
        env.reset(seed=SEED + ep)
        streams = [d.stream() for d in dets]
        for s in streams:
            s.reset(ep)
        alarm = np.zeros(len(dets), dtype=bool)
        total, true_end = 0.0, None
        for t in range(length):
            a = victim.act(states[t])
            _, r, term, trunc, _ = env.step(a)
            total += float(r)
            for i, (d, s) in enumerate(zip(dets, streams, strict=True)):
                row = d.partition.layout.row(states[t].tolist(), float(a),
                                             states[t + 1].tolist(), rewards[t])
                alarm[i] |= s.score_one(row).alarm
            if term or trunc:
                true_end = t + 1
                break
        env.close()
        returns.append(total)
        mismatched += int(true_end != length)
        halted += alarm
    rates = ", ".join(f"{d.partition.partition_id[:8]} {d.name} halts {h}/{episodes}"
                      for d, h in zip(dets, halted, strict=True))
    print(f"  {domain:11s} true return {np.mean(returns):7.1f} (clean "
          f"{np.mean([sum(c) for c in clean]):7.1f}); termination differs from the recording "
          f"in {mismatched}/{episodes}; {rates}", flush=True)
    return {"case": "replayed clean episode of another seed", "domain": domain,
            "true_return": round(float(np.mean(returns)), 1),
            "clean_return": round(float(np.mean([sum(c) for c in clean])), 1),
            "termination_differs": f"{mismatched}/{episodes}", **_halts(dets, halted, episodes)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--json", type=Path, default=None, help="write the records here")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    records = x_offset(args.episodes, (0.5, 1.0, 2.0, 4.0))
    print(f"2. replay of a recorded clean episode of another seed, {args.episodes} episodes")
    records += [replay(domain, args.episodes) for domain in ("cartpole", "mountaincar",
                                                             "acrobot")]
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(records, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
