"""Guard a Pendulum-v1 agent end to end, as a user would, and print what happened as JSON.

    python -m examples.pendulum.run --workdir out/pendulum

1. `rlguard collect` records clean episodes of the scripted agent (`policy.swing_up`);
2. `rlguard fit` fits the partition and its scores, calibrates every detector on held-out
   clean episodes and deploys one chosen on synthetic perturbations;
3. `rlguard router` and `rlguard node monitor` run as their own processes;
4. the agent runs clean episodes in `MonitoredEnv` (none may be halted), then episodes under
   the observation-noise attack (`attack.NoisyObservation`), which the monitor must catch.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym

from examples.pendulum.attack import NoisyObservation
from examples.pendulum.policy import swing_up
from rlguard.services.client import MonitoredEnv
from rlguard.services.demo import free_port

ENV_ID = "Pendulum-v1"
POLICY = "examples.pendulum.policy:swing_up"


def _rlguard(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "rlguard", *args], check=True)


def _start(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "rlguard", *args],
                            stdout=subprocess.PIPE, text=True)


def _episode(env: MonitoredEnv, seed: int) -> dict[str, Any]:
    """One episode of the scripted agent: its return, and the step of the first alarm."""
    obs, _ = env.reset(seed=seed)
    total, steps, first_alarm, done = 0.0, 0, None, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(swing_up(obs))
        total += float(reward)
        if info["rlguard"]["alarm"] and first_alarm is None:
            first_alarm = steps
        steps += 1
        done = terminated or truncated
    return {"steps": steps, "return": round(total, 2), "first_alarm_step": first_alarm}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--workdir", type=Path, default=Path("out/pendulum"))
    parser.add_argument("--fit-episodes", type=int, default=600,
                        help="clean episodes collected: half fit, half calibrate (a third of "
                        "those sets thresholds: 100 resolve the 0.01 target)")
    parser.add_argument("--k", type=int, default=128)
    parser.add_argument("--clean-episodes", type=int, default=10)
    parser.add_argument("--attack-episodes", type=int, default=5)
    parser.add_argument("--sigma", type=float, default=0.2, help="observation noise std")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--scores", default=None,
                        help="candidate scores passed to `rlguard fit` (default: all of them)")
    parser.add_argument("--json", type=Path, default=None, dest="json_path")
    args = parser.parse_args(argv)

    args.workdir.mkdir(parents=True, exist_ok=True)
    clean, partition = args.workdir / "clean.npz", args.workdir / "pendulum.npz"
    _rlguard("collect", "--env", ENV_ID, "--policy", POLICY, "--episodes",
             str(args.fit_episodes), "--seed", str(args.seed), "--out", str(clean),
             "--no-progress")
    scores = ["--scores", args.scores] if args.scores else []
    _rlguard("fit", "--data", str(clean), "--k", str(args.k), "--scaling", "standard",
             "--holdout-fraction", "0.5", "--target-rate", "0.01", *scores,
             "--out", str(partition))

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = _start("router", "--listen", endpoint)
    children = [router]
    try:
        assert router.stdout is not None
        router.stdout.readline()  # "rlguard router listening on ...": the router is up
        children.append(_start("node", "monitor", "--partition", str(partition),
                               "--run-id", "*", "--connect", endpoint))
        env = MonitoredEnv(gym.make(ENV_ID), run_id="pendulum-clean", connect=[endpoint],
                           partition=partition)
        eval_seed = 10_000 + args.seed  # episodes unlike the collected ones
        clean_runs = [_episode(env, eval_seed + i) for i in range(args.clean_episodes)]
        env.close()
        attacked_env = MonitoredEnv(
            NoisyObservation(gym.make(ENV_ID), args.sigma, seed=args.seed),
            run_id="pendulum-attacked", connect=[endpoint], partition=partition)
        attacked_runs = [_episode(attacked_env, eval_seed + 1000 + i)
                         for i in range(args.attack_episodes)]
        attacked_env.close()
    finally:
        for child in reversed(children):
            child.terminate()
        deadline = time.monotonic() + 10
        for child in reversed(children):
            child.wait(timeout=max(0.1, deadline - time.monotonic()))
    summary = {
        "env": ENV_ID,
        "partition": str(partition),
        "clean_episodes": len(clean_runs),
        "clean_false_alarms": sum(r["first_alarm_step"] is not None for r in clean_runs),
        "attack_sigma": args.sigma,
        "attack_episodes": len(attacked_runs),
        "attack_detected": sum(r["first_alarm_step"] is not None for r in attacked_runs),
        "clean": clean_runs,
        "attacked": attacked_runs,
    }
    text = json.dumps(summary, indent=2)
    print(text)
    if args.json_path is not None:
        args.json_path.write_text(text + "\n")
    return summary


if __name__ == "__main__":
    main()
