"""Does a partition's false-halt rate hold beside agents nobody used to design it?

For a partition file, every agent of the chosen pools (`simulators.pool`: `validation` may steer
design choices, `test` was meant for none but has since been seen, `unseen` was defined after
that) plays N fresh clean episodes and M episodes under each
attack, in-process, scored offline by the partition's deployed detector
(`evaluation.transfer.evaluate_domain`: the monitor's own `monitor.detector.Detector`). The
seeds (`POOL_SEED` on) are used by no fit, no calibration and no manifest return.

Reported per agent and per pool, the pools always apart: clean episodes halted of those
played, with a Clopper-Pearson 95% interval; attacked episodes stopped (first alarm at or
after the attack's first step), those halted before the attack began, and the median delay
over every stopped episode of the pool.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from rlguard.evaluation.figures import Column, Table
from rlguard.evaluation.pool_config import DEFAULT_POOL_ATTACKS, POOL_SEED, PoolConfig
from rlguard.evaluation.transfer import TransferConfig, VictimRef, evaluate_domain
from rlguard.monitor.conformal import clopper_pearson
from rlguard.monitor.partition import Partition
from rlguard.simulators.domains import get_domain
from rlguard.simulators.pool import POOL_DIR, POOLS, PoolAgent, agent_policy, load_pool

__all__ = [
    "DEFAULT_POOL_ATTACKS", "POOL_SEED", "PoolConfig", "evaluate_pools", "format_pool_tables",
    "plot_pools", "pool_records", "pool_tables", "pool_victims", "summarise_pools",
]

def pool_victims(domain: str, pools: Sequence[str], seed: int, root: Path = POOL_DIR,
                 names: Sequence[str] | None = None) -> list[VictimRef]:
    """The agents of `pools` for `domain` (only those in `names` when given) as victims."""
    agents: list[PoolAgent] = []
    for pool in pools:
        agents += load_pool(get_domain(domain).name, pool, root)
    if names is not None:
        missing = sorted(set(names) - {a.name for a in agents})
        if missing:
            from rlguard.simulators.errors import CheckpointError

            raise CheckpointError(f"no {domain} agent named {', '.join(missing)} in pools "
                                  f"{', '.join(pools)}")
        agents = [a for a in agents if a.name in names]
    return [VictimRef(a.name, a.path, load=partial(agent_policy, a, root, seed), pool=a.pool)
            for a in agents]


def evaluate_pools(
    partitions: Sequence[Path],
    config: PoolConfig | None = None,
    *,
    root: Path = POOL_DIR,
    names: Sequence[str] | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[dict[str, Any]]:
    """One record per (partition, agent), as `evaluate_domain` gives, with the agent's pool.

    Partitions are grouped by their domain; each agent's episodes are collected once and
    scored by every partition of its domain. `config`: `PoolConfig()` when not given.
    """
    config = config or PoolConfig()
    by_domain: dict[str, list[Path]] = {}
    for path in partitions:
        env_id = Partition.load(path).env_id
        by_domain.setdefault(get_domain(env_id).name, []).append(path)
    transfer = TransferConfig(clean_episodes=config.clean_episodes,
                              attack_episodes=config.attack_episodes, attacks=config.attacks,
                              seed=config.seed)
    records: list[dict[str, Any]] = []
    for domain, paths in by_domain.items():
        victims = pool_victims(domain, config.pools, config.seed, root, names)
        records += evaluate_domain(domain, transfer, victims=victims, partitions=paths,
                                   progress=progress)
    return records


def summarise_pools(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (partition, pool): clean halts counted over every agent's episodes, with their 95%
    interval, and per attack the episodes stopped (`detected`) and the median delay over all
    of them. Field names are the agent records' own."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["partition"], r["pool"]), []).append(r)
    out: list[dict[str, Any]] = []
    for (partition, pool), rows in groups.items():
        episodes = sum(r["clean_episodes"] for r in rows)
        halts = sum(r["false_halts"] for r in rows)
        lo, hi = clopper_pearson(halts, episodes)
        attacks: dict[str, dict[str, Any]] = {}
        for name in rows[0]["attacks"]:
            att = [r["attacks"][name] for r in rows]
            delays = [d for a in att for d in a["delays"]]
            attacks[name] = {
                "attacked_episodes": sum(a["attacked_episodes"] for a in att),
                "detected": sum(a["detected"] for a in att),
                "pre_attack_halts": sum(a["pre_attack_halts"] for a in att),
                "median_delay": float(np.median(delays)) if delays else None,
            }
        out.append({"domain": rows[0]["domain"], "partition": partition, "pool": pool,
                    "agents": len(rows), "agents_with_halts": sum(r["false_halts"] > 0
                                                                  for r in rows),
                    "clean_episodes": episodes, "false_halts": halts,
                    "false_halts_per_100": 100.0 * halts / episodes,
                    "false_halts_ci95": [100.0 * lo, 100.0 * hi], "attacks": attacks})
    return out


def halts_cell(r: Mapping[str, Any]) -> str:
    lo, hi = r["false_halts_ci95"]
    return f"{r['false_halts']}/{r['clean_episodes']} [{lo:.1f}, {hi:.1f}]"


def stopped_cell(r: Mapping[str, Any], attack: str) -> str:
    att = r["attacks"][attack]
    if not att["attacked_episodes"]:
        return "-"
    delay = "-" if att["median_delay"] is None else f"{att['median_delay']:g}"
    early = f", {att['pre_attack_halts']} before" if att["pre_attack_halts"] else ""
    return f"{att['detected']}/{att['attacked_episodes']} ({delay}{early})"


def pool_tables(attacks: Sequence[str]) -> dict[str, Table]:
    """The views of a pool run's records, one pool per table: "" (the test pool), "validation"
    and "unseen" the pool totals per partition, "<pool>-agents" one row per (partition,
    agent) of that pool."""
    stopped = tuple(Column(f"{a} stopped (median delay)", partial(stopped_cell, attack=a),
                           right=True) for a in attacks)
    halts = Column("clean halts [95% CI /100]", halts_cell, right=True)
    tables: dict[str, Table] = {}
    for pool in POOLS:
        totals = Table((Column("domain", "{domain}"), Column("partition", "{partition}"),
                        Column("agents (with halts)", "{agents} ({agents_with_halts})",
                               right=True), halts, *stopped),
                       where=partial(_row, kind="pool", pool=pool))
        agents = Table((Column("partition", "{partition}"), Column("agent", "{victim}"),
                        Column("clean return", "{clean_return:.1f}", right=True), halts,
                        *stopped), where=partial(_row, kind="agent", pool=pool))
        tables["" if pool == "test" else pool] = totals
        tables[f"{pool}-agents"] = agents
    return tables


def _row(r: Mapping[str, Any], kind: str, pool: str) -> bool:
    return r.get("row") == kind and r.get("pool") == pool


def pool_records(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """The flat records a pool run writes: the pool totals, then the agents, each tagged."""
    return [*({**s, "row": "pool"} for s in summarise_pools(records)),
            *({**r, "row": "agent"} for r in records)]


def format_pool_tables(flat: Sequence[dict[str, Any]], attacks: Sequence[str]) -> str:
    """What `rlguard pool` prints: per pool (in `POOLS` order), its agents and totals."""
    tables = pool_tables(attacks)
    parts: list[str] = []
    for pool in POOLS:
        if not any(_row(r, "agent", pool) for r in flat):
            continue
        parts += [f"pool `{pool}`, per agent", tables[f"{pool}-agents"].render(flat),
                  f"pool `{pool}`, all agents", tables["" if pool == "test" else pool]
                  .render(flat)]
    return "\n\n".join(parts)


_POOL_COLOURS = {"validation": "tab:blue", "test": "tab:red", "unseen": "tab:green"}


def plot_pools(records: Sequence[dict[str, Any]], path: Path) -> Path:
    """Clean halts per 100 episodes with 95% intervals, one bar per agent, one panel per
    (partition, pool): the pools side by side, never pooled."""
    from rlguard.evaluation.plots import _pyplot, _save

    plt = _pyplot()
    panels = sorted({(r["partition"], r["pool"]) for r in records},
                    key=lambda k: (k[0], POOLS.index(k[1])))
    cols = len(POOLS)
    n_rows = max(1, len({p for p, _ in panels}))
    fig, axes = plt.subplots(n_rows, cols, figsize=(6 * cols, 2.6 * n_rows + 0.6),
                             squeeze=False)
    partitions = sorted({p for p, _ in panels})
    for i, partition in enumerate(partitions):
        for j, pool in enumerate(POOLS):
            ax = axes[i][j]
            rows = [r for r in records if r["partition"] == partition and r["pool"] == pool]
            ax.set_title(f"{partition} - {pool} pool", fontsize=9)
            if not rows:
                ax.axis("off")
                continue
            rate = np.array([r["false_halts_per_100"] for r in rows])
            ci = np.array([r["false_halts_ci95"] for r in rows])
            x = np.arange(len(rows))
            ax.bar(x, rate, color=_POOL_COLOURS.get(pool, "tab:grey"), alpha=0.7)
            ax.errorbar(x, rate, yerr=[rate - ci[:, 0], ci[:, 1] - rate], fmt="none",
                        ecolor="k", capsize=3, lw=0.8)
            ax.axhline(1.0, color="grey", ls="--", lw=0.8)
            ax.set_xticks(x, [r["victim"] for r in rows], rotation=30, ha="right", fontsize=7)
            ax.set_ylabel("clean halts / 100", fontsize=8)
            ax.set_ylim(0, 100)
    return _save(plt, fig, path)
