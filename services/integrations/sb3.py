"""`VecMonitoredEnv`: a Stable-Baselines3 `VecEnvWrapper` guarded by the monitor, so that
`model.predict` loops and `evaluate_policy` run guarded. Needs `pip install 'rlguard[sb3]'`.

One run for all N sub-envs, as `rlguard.services.client.MonitoredVectorEnv`: each step publishes ONE
`TransitionBlock` (sub-env i is lane i) and, gated, waits for its one `ScoreBlock`. SB3 resets a
finished sub-env inside `step_wait` (its last observation in `infos[i]["terminal_observation"]`);
that observation is the row's s', and the new episode's first one starts the lane's next
episode. An alarm under `on_alarm="truncate"` resets that sub-env at once: `dones[i]` is True,
`infos[i]["TimeLimit.truncated"]` True, and the returned observation is the new episode's
first, as SB3 does at a time limit. Wrap the raw `VecEnv` (inside any `VecNormalize`): the
monitor judges observations as `rlguard collect` recorded them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rlguard.protocol import Spaces
from rlguard.services.client import Guard, GuardError, OnAlarm, check_partition_spaces, judge_lanes
from rlguard.simulators.spaces import action_value, describe_spaces, flat_observation

try:
    from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
except ImportError as exc:  # the optional extra
    msg = ("rlguard.services.integrations.sb3 needs stable-baselines3: "
           f"pip install 'rlguard[sb3]' ({exc})")
    raise ImportError(msg) from exc


class VecMonitoredEnv(VecEnvWrapper):  # type: ignore[misc]
    """An SB3 `VecEnv` guarded as one run (see the module's doc)."""

    def __init__(self, venv: VecEnv, *, run_id: str | None = None,
                 connect: list[str] | None = None, on_alarm: OnAlarm = "truncate",
                 gate: bool = True, partition: str | Path | None = None,
                 guard: Guard | None = None, **options: Any) -> None:
        super().__init__(venv)
        if on_alarm not in ("truncate", "raise", "warn"):
            msg = f"on_alarm must be truncate, raise or warn, got {on_alarm!r}"
            raise GuardError(msg)
        if partition is not None:
            check_partition_spaces(partition, venv)
        self._spaces = Spaces.model_validate(describe_spaces(venv))
        self.on_alarm: OnAlarm = on_alarm
        self.gate = gate
        self._owns_guard = guard is None
        self.guard = guard or Guard(run_id=run_id, connect=connect, **options)
        self.guard.open()
        self._obs: list[list[float]] = []
        self._alarmed = np.zeros(self.num_envs, dtype=bool)
        self._actions: Any = None
        spec = venv.get_attr("spec")[0] if venv.num_envs else None
        self._domain = spec.id if spec is not None else type(venv).__name__
        #: The last step's reports, one per sub-env (also in each `infos[i]["rlguard"]`).
        self.reports: list[dict[str, Any]] = []

    def _flat(self, observation: Any) -> list[float]:
        return flat_observation(self.observation_space, observation).tolist()

    def _start(self, lanes: list[int]) -> None:
        self.guard.start_lanes({i: self._obs[i] for i in lanes}, self._domain, self._spaces)
        self._alarmed[lanes] = False

    def reset(self) -> Any:
        obs = self.venv.reset()
        self.guard.poll()  # scores of the last episodes are of no use any more
        self._obs = [self._flat(obs[i]) for i in range(self.num_envs)]
        self._start(list(range(self.num_envs)))
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions
        self.venv.step_async(actions)

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        n = self.num_envs
        dones = np.array(dones, dtype=bool)
        # A finished sub-env was reset already: its row's s' is the terminal observation.
        s_next = [self._flat(infos[i]["terminal_observation"] if dones[i] else obs[i])
                  for i in range(n)]
        truncated = [bool(dones[i] and infos[i].get("TimeLimit.truncated", False))
                     for i in range(n)]
        terminated = [bool(dones[i]) and not truncated[i] for i in range(n)]
        lanes = list(range(n))
        global_steps = self.guard.publish_block(
            lanes, self._obs, [action_value(self.action_space, self._actions[i]) for i in lanes],
            s_next, [float(r) for r in rewards], terminated, truncated)
        lost = False
        if self.gate:
            got = self.guard.verdicts(global_steps)
            lost, scores = got is None, got or []
        else:
            scores = self.guard.poll()
        self.reports, to_reset = judge_lanes(self.guard, lanes, global_steps, scores, lost,
                                             dones, self._alarmed, self.on_alarm)
        for i in to_reset:  # ended by the guard: SB3's time-limit form of an episode's end
            first, _ = self.venv.env_method("reset", indices=[i])[0]
            infos[i]["terminal_observation"] = np.array(obs[i])  # not done: its current one
            infos[i]["TimeLimit.truncated"] = True
            obs[i] = first
            dones[i] = True
        self._obs = [self._flat(obs[i]) for i in range(n)]
        restarted = np.flatnonzero(dones).tolist()
        if restarted:
            self._start(restarted)
        for i in range(n):
            infos[i]["rlguard"] = self.reports[i]
        return obs, rewards, dones, infos

    def close(self) -> None:
        if self._owns_guard:
            self.guard.close()
        self.venv.close()

