"""Minari datasets, the standard format of offline RL data, as rlguard's clean transitions.

`load_minari(dataset_id)` reads a LOCAL Minari dataset (no download: a monitor is fitted on data
the user has) into a `TransitionBatch` for `rlguard fit --minari`; `export_minari(batch, id)`
writes a batch's or a recording's clean episodes as a new local Minari dataset for
`rlguard export-minari`. Both go through Minari's own API (`minari.load_dataset`,
`minari.create_dataset_from_buffers`); where datasets live is Minari's business
(`MINARI_DATASETS_PATH`, default `~/.minari/datasets`). Needs `pip install 'rlguard[minari]'`.

A Minari episode of T steps holds T + 1 observations: row t is <o_t, a_t, o_{t+1}, r_t>.
Only Box and Discrete observation and action spaces are taken, as everywhere in rlguard.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from rlguard.protocol.batch import TransitionBatch
from rlguard.protocol.errors import RlguardError
from rlguard.simulators.errors import DomainError
from rlguard.simulators.spaces import SPACES_KEY, canonical_env_id, describe_space, make_space

try:
    import minari
    from minari.data_collector import EpisodeBuffer
except ImportError as exc:  # the optional extra
    msg = ("rlguard.services.integrations.minari needs minari: "
           f"pip install 'rlguard[minari]' ({exc})")
    raise ImportError(msg) from exc

__all__ = ["MinariError", "MinariExport", "export_minari", "load_minari"]


class MinariError(RlguardError):
    """A Minari dataset that cannot be read or written as rlguard's clean transitions."""


def _flat(space: gym.Space[Any], values: Any, rows: int, what: str) -> np.ndarray:
    """An episode's observations or actions as (rows, width) floats."""
    if not isinstance(values, np.ndarray):  # a Dict or Tuple space stores dicts and tuples
        msg = f"{what} of space {space} are not one array: rlguard takes Box or Discrete spaces"
        raise MinariError(msg)
    out = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    if len(out) != rows:
        raise MinariError(f"{what}: {len(out)} rows, expected {rows}")
    return out


def load_minari(dataset_id: str) -> TransitionBatch:
    """The transitions of every episode of the local Minari dataset `dataset_id`, label 0.

    The batch's domain is the env id the dataset records (its `env_spec`), else the dataset
    id; its meta carries the dataset's spaces, so a client checks its env against them."""
    try:
        dataset = minari.load_dataset(dataset_id, download=False)
    except FileNotFoundError as exc:
        known = sorted(minari.list_local_datasets())
        msg = (f"no local Minari dataset {dataset_id!r} (local: {', '.join(known) or 'none'};"
               " MINARI_DATASETS_PATH sets where they live)")
        raise MinariError(msg) from exc
    except (ValueError, OSError, KeyError) as exc:  # a malformed id or an unreadable dataset
        raise MinariError(f"Minari dataset {dataset_id!r}: {exc}") from exc
    try:
        spaces = {"observation_space": describe_space(dataset.observation_space),
                  "action_space": describe_space(dataset.action_space)}
    except DomainError as exc:
        raise MinariError(f"Minari dataset {dataset_id!r}: {exc}") from exc
    columns: dict[str, list[np.ndarray]] = {k: [] for k in (
        "s", "a", "s_next", "r", "episode", "step", "terminated", "truncated")}
    for number, ep in enumerate(dataset.iterate_episodes()):
        steps = len(ep)
        if steps == 0:
            continue
        obs = _flat(dataset.observation_space, ep.observations, steps + 1,
                    f"episode {ep.id}'s observations")
        columns["s"].append(obs[:-1])
        columns["s_next"].append(obs[1:])
        columns["a"].append(_flat(dataset.action_space, ep.actions, steps,
                                  f"episode {ep.id}'s actions"))
        columns["r"].append(np.asarray(ep.rewards, dtype=np.float64).reshape(-1))
        columns["episode"].append(np.full(steps, number, dtype=np.int64))
        columns["step"].append(np.arange(steps, dtype=np.int64))
        columns["terminated"].append(np.asarray(ep.terminations, dtype=bool).reshape(-1))
        columns["truncated"].append(np.asarray(ep.truncations, dtype=bool).reshape(-1))
    if not columns["s"]:
        raise MinariError(f"Minari dataset {dataset_id!r} holds no steps")
    joined = {k: np.concatenate(v) for k, v in columns.items()}
    env_spec = dataset.spec.env_spec
    return TransitionBatch(
        domain=env_spec.id if env_spec is not None else dataset_id,
        label=np.zeros(len(joined["r"]), dtype=np.int64),
        meta={SPACES_KEY: spaces, "minari": dataset_id},
        **joined,
    )


@dataclass(frozen=True)
class MinariExport:
    """What `export_minari` wrote and what it left out."""

    dataset_id: str
    episodes: int
    steps: int
    attacked: int  # episodes with a perturbed (nonzero label) row: not clean
    broken: int  # episodes that are no chain o_0 .. o_T from a reset (lost rows, a late start)


def _spaces(batch: TransitionBatch) -> tuple[gym.Space[Any], gym.Space[Any]]:
    recorded = batch.meta.get(SPACES_KEY)
    if recorded is not None:
        return make_space(recorded["observation_space"]), make_space(recorded["action_space"])
    try:  # a batch of one of our domains, written before batches recorded their spaces
        env = gym.make(canonical_env_id(batch.domain))
    except gym.error.Error as exc:
        msg = (f"the batch records no spaces and {batch.domain!r} is no gymnasium env id "
               f"({exc}): recollect it with this rlguard")
        raise MinariError(msg) from exc
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


def _values(space: gym.Space[Any], rows: np.ndarray) -> np.ndarray:
    """Flat float rows as the space's own values (Discrete indices, shaped Box arrays)."""
    if isinstance(space, gym.spaces.Discrete):
        return rows[:, 0].astype(np.int64)
    return rows.reshape((len(rows), *space.shape)).astype(space.dtype)


def export_minari(batch: TransitionBatch, dataset_id: str, *, author: str | None = None,
                  description: str | None = None) -> MinariExport:
    """Write the batch's clean episodes as the local Minari dataset `dataset_id`.

    An episode is written when none of its rows is perturbed and its rows chain from a reset
    (steps 0, 1, ... with each s' the next row's s): a Minari episode is o_0 .. o_T, which a
    recording with lost samples or an episode joined late is not. The env is recorded (its
    spec, so `recover_environment` works) when the batch's domain is a gymnasium id."""
    obs_space, act_space = _spaces(batch)
    buffers, attacked, broken = [], 0, 0
    ids, starts = np.unique(batch.episode, return_index=True)
    for start in np.sort(starts):
        rows = np.flatnonzero(batch.episode == batch.episode[start])
        if np.any(batch.label[rows]):
            attacked += 1
            continue
        s, s_next = batch.s[rows], batch.s_next[rows]
        if not (np.array_equal(batch.step[rows], np.arange(len(rows)))
                and np.array_equal(s[1:], s_next[:-1])):
            broken += 1
            continue
        buffers.append(EpisodeBuffer(
            observations=_values(obs_space, np.vstack([s, s_next[-1:]])),
            actions=_values(act_space, batch.a[rows]),
            rewards=batch.r[rows].tolist(),
            terminations=batch.terminated[rows].tolist(),
            truncations=batch.truncated[rows].tolist(),
        ))
    if not buffers:
        msg = (f"no clean episode to export: of {len(ids)}, {attacked} carry perturbed rows "
               f"and {broken} are no chain from a reset")
        raise MinariError(msg)
    gym_id = canonical_env_id(batch.domain)
    try:
        env: str | None = gym.spec(gym_id).id
    except gym.error.Error:
        env = None  # not a registered env: the dataset records its spaces only
    with warnings.catch_warnings():
        # Minari nags about each metadata field left out (permalink, email, eval env ...).
        warnings.filterwarnings("ignore", message=".* is set to None", category=UserWarning)
        try:
            minari.create_dataset_from_buffers(
                dataset_id, buffers, env=env, observation_space=obs_space,
                action_space=act_space, algorithm_name=", ".join(batch.policies) or None,
                author=author,
                description=description or f"clean episodes recorded by rlguard ({batch.domain})",
            )
        except ValueError as exc:  # a malformed id, an existing dataset
            raise MinariError(f"Minari dataset {dataset_id!r}: {exc}") from exc
    return MinariExport(dataset_id, len(buffers), int(sum(len(b) for b in buffers)),
                        attacked, broken)
