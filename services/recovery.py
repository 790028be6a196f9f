"""Recovery on the agent's side: the reconstruction of `rlguard.monitor.recovery` set up from a
partition file, and the `Recovery` message saying what the agent acted on.

The agent reconstructs, not the monitor (docs/recovery.md): the monitor's verdict path stays
what it was, the agent knows the actions it took and what it acted on, and the forward model
is the one in the partition file the monitor serves (its id is checked against every score).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from rlguard.monitor.partition import Partition
from rlguard.monitor.recovery import PerturbationBudget, Reconstructor, RecoveryError, RecoveryStep
from rlguard.protocol import Recovery

__all__ = ["domain_of", "reconstructor_for", "recovery_message"]


def domain_of(env_id: str) -> str | None:
    """The rlguard domain whose gymnasium id (or name) is `env_id`, if any."""
    from rlguard.simulators.domains import DOMAINS

    for name, spec in DOMAINS.items():
        if env_id in (name, spec.gym_id):
            return name
    return None


def reconstructor_for(partition: str | Path | Partition, budget: PerturbationBudget | None,
                      domain: str | None) -> Reconstructor:
    """The reconstruction with the partition's forward model, under `budget` (default: the
    threat model of `domain`, `rlguard.simulators.attacks.factory.threat_budget`)."""
    if budget is None:
        if domain is None:
            msg = ("recovery needs the perturbation budget: pass budget=PerturbationBudget(...) "
                   "(the env is not one of rlguard's domains)")
            raise RecoveryError(msg)
        from rlguard.simulators.attacks.factory import threat_budget

        budget = PerturbationBudget(**threat_budget(domain))
    loaded = partition if isinstance(partition, Partition) else Partition.load(partition)
    return Reconstructor.from_partition(loaded, budget)


def recovery_message(run_id: str, step: RecoveryStep, observed: NDArray[np.float64], *,
                     episode: int, step_index: int, global_step: int, lane: int | None = None,
                     session: str | None = None) -> Recovery:
    """What the agent acted on at this step (or that it halted: `step.safe` is False)."""
    if step.source == "observed":
        raise RecoveryError("an observation acted on as observed is not a recovery")
    return Recovery(run_id=run_id, episode=episode, step=step_index, global_step=global_step,
                    observed=np.asarray(observed, dtype=np.float64).tolist(),
                    estimate=step.estimate.tolist(), source=step.source, spread=step.spread,
                    open_loop=step.open_loop, halted=not step.safe, lane=lane, session=session)
