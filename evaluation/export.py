"""Our simulators' transitions in the authors' text format, for all four domains.

`export_domain(domain, root)` writes, for one domain, the folder tree the authors published for
the grid and CartPole (see ../shared/paper-data/README.md and `evaluation.paper_data`, the reader
this writer is checked against), so `rlguard paper-data` runs unchanged on it:

    <root>/<domain>/w-0.7/standard_transitions.txt   H = 200 clean episodes (Algorithm 1)
                          validation.txt             1000 more clean episodes (another seed)
                          uniform.txt                N attacked episodes each (default 100)
                          strategic.txt
                          q_attack.txt               our `qvalue` attack
                          multiobj.txt               our `mo-0.7`
    <root>/<domain>/w-0.2/standard_transitions.txt   the same clean files (copies)
                          validation.txt
                          multiobj.txt               our `mo-0.2`

The reader takes the domain from the folder's parent and Table 3's MO column from `w-X`. The
timed attacks are written once, in `w-0.7` (`timed_in_every_folder=True` copies them into `w-0.2`
too, as the authors' folders each hold all four files).

Rows. Clean: `s..., a, s'..., r`; attack files: `s..., a, s'..., r, label`, as the victim
perceives them, with the attack inside the loop (`AttackedEnv`): perceived s, the victim's action
(= the executed one: state attacks only), perceived s', perceived reward (= the true one), and
label = `decision.label` of the decision on that row's s' (0 = none, i = vector i of the
domain's set; only the set-based attacks are exported, so labels are 0..6). Fields are
`repr(float)`, which round-trips exactly, so within an episode each row's s is bit-for-bit the
previous row's s' and the reader's chaining never splits an episode.

The reset observation is shown to the victim unperturbed. The format has a label for every
row's s' but none for the first row's s (the reset observation is no row's s'), so a perturbed
reset observation could not be told apart from a clean one: the first row of an episode would
carry a perturbed s under label 0 and count as a clean transition. The strategy still decides
on the reset observation (`UnperturbedReset` calls it and discards the decision), so its RNG
stream and the MO attacker's step counter run exactly as in `AttackedEnv` with the bare
strategy; only that one perturbation per episode is withheld (`FileExport.reset_withheld`
counts them). `unperturbed_reset=False` keeps it (and its ground truth is then lost).

Episode boundaries are not marked in the format: the reader starts an episode wherever s differs
from the previous row's s'. Two consecutive episodes would merge if the next episode's first
(perceived) s equalled the previous episode's last (perceived) s'. With continuous states that
does not happen; on the grid it could: an attacked episode truncated at K with its last s'
perceived as cell 41, the next episode's (unperturbed) start. Re-running the next episode would
not help there (the start is always that cell), so the PREVIOUS episode, the one ending on that
cell, is dropped, and the episode count made up with further episodes (the env and attack
streams continue, so the file stays deterministic). `FileExport.dropped` counts them (0 in every
file of the default export); what the reader recovers is then exactly what was written.

Everything is seeded: env and attack of each file use `seed + FILE_SEED_OFFSETS[file]`, so the
same seed writes byte-identical files.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rlguard.protocol.batch import TransitionBatch
from rlguard.simulators.attacks import make_attack
from rlguard.simulators.attacks.base import AttackDecision, AttackStrategy, no_attack
from rlguard.simulators.attacks.wrappers import AttackedEnv
from rlguard.simulators.domains import get_domain, make_env
from rlguard.simulators.errors import DomainError

if TYPE_CHECKING:  # the victims' torch loads only when a victim is (the CLI's start-up stays light)
    from rlguard.simulators.victims import Victim

__all__ = [
    "ATTACK_FILES",
    "CLEAN_EPISODES",
    "DEFAULT_ATTACK_EPISODES",
    "DOMAIN_ORDER",
    "EVALUATION_ENV",
    "FILE_SEED_OFFSETS",
    "MO_FOLDERS",
    "VALIDATION_EPISODES",
    "Collected",
    "DomainExport",
    "FileExport",
    "UnperturbedReset",
    "collect_episodes",
    "export_domain",
    "format_rows",
    "write_paper_file",
]

DOMAIN_ORDER: tuple[str, ...] = ("grid", "cartpole", "mountaincar", "acrobot")
#: Env options of the default evaluation beyond a domain's own. The authors' grid is
#: deterministic (one distinct 13-step episode), where "0 false halts" cannot fail; a real grid
#: task slips (1 action in 10 replaced by a random one) and starts anywhere near the start cell.
EVALUATION_ENV: dict[str, dict[str, Any]] = {
    "grid": {"slip_probability": 0.1, "start_spread": 1},
}
CLEAN_EPISODES = 200  # H, Section 6.1
# 500 calibrate (about 170 references, 330 thresholds), 500 clean test episodes: 1 false halt
# per 100 is resolvable.
VALIDATION_EPISODES = 1000
DEFAULT_ATTACK_EPISODES = 100
CLEAN_FILE = "standard_transitions.txt"  # the names `rlguard.evaluation.paper_data` looks for
VALIDATION_FILE = "validation.txt"
# file stem (authors' name) -> our attack name; the set-based attacks only (labels 1..6)
ATTACK_FILES: dict[str, str] = {
    "uniform": "uniform",
    "strategic": "strategic",
    "q_attack": "qvalue",
}
MO_FOLDERS: dict[str, str] = {"w-0.7": "mo-0.7", "w-0.2": "mo-0.2"}  # folder -> multiobj.txt
# env and attack seed of each file = seed + offset (distinct streams per file)
FILE_SEED_OFFSETS: dict[str, int] = {
    "standard_transitions": 0,
    "validation": 1,
    "uniform": 2,
    "strategic": 3,
    "q_attack": 4,
    "mo-0.7": 5,
    "mo-0.2": 6,
}
MAX_DROPS = 1000  # per file: more merges than this means something is wrong, not bad luck

Tick = Callable[[int], None]


@dataclass(frozen=True)
class Collected:
    """Episodes as perceived (`batch`), with the true s' and reward of each row."""

    batch: TransitionBatch
    s_next_true: np.ndarray
    r_true: np.ndarray
    dropped: int  # episodes dropped because the next one would have merged with them
    reset_withheld: int = 0  # reset observations the strategy attacked, shown unperturbed


class UnperturbedReset(AttackStrategy):
    """`inner`, except that the decision on each episode's reset observation is discarded.

    `inner.decide` is still called on it (same RNG draws, same step counter), its decision
    replaced by no attack; `withheld` counts the discarded decisions that were attacks.
    """

    def __init__(self, inner: AttackStrategy) -> None:
        super().__init__(inner.ctx, seed=None)
        self.inner = inner
        self.name = inner.name
        self.withheld = 0
        self._at_reset = True

    def reset(self, seed: int | None = None) -> None:
        self.inner.reset(seed)
        self._at_reset = True

    def decide(self, obs_true: np.ndarray, victim: Victim) -> AttackDecision:
        decision = self.inner.decide(obs_true, victim)
        if self._at_reset:
            self._at_reset = False
            self.withheld += int(decision.attacked)
            return no_attack(self.ctx.state_dim)
        return decision


def collect_episodes(
    victim: Victim,
    domain: str,
    strategy: AttackStrategy,
    episodes: int,
    seed: int,
    *,
    unperturbed_reset: bool = True,
    tick: Tick | None = None,
    env_kwargs: Mapping[str, Any] | None = None,
) -> Collected:
    """`episodes` episodes of `victim` under `strategy`, as the victim perceives them.

    The env is the default evaluation's (`EVALUATION_ENV`: the grid slips) unless `env_kwargs`
    names another; `{}` is the domain's own env, the one the shipped partitions are fitted on.

    One env seeded once with `seed` (its resets continue one stream), the strategy re-seeded with
    `seed`. The batch's label is the decision on each row's s'. An episode whose last s' equals the
    next episode's first s (they would merge in the text format) is dropped and the count made up
    with further episodes (`Collected.dropped`).
    """
    spec = get_domain(domain)
    if victim.domain != spec.name:
        raise DomainError(f"victim is for {victim.domain!r}, not {spec.name!r}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if unperturbed_reset:
        strategy = UnperturbedReset(strategy)
    strategy.reset(seed)
    kwargs = EVALUATION_ENV.get(spec.name, {}) if env_kwargs is None else env_kwargs
    env = AttackedEnv(make_env(spec.name, seed=seed, **kwargs), strategy, victim)
    kept: list[dict[str, np.ndarray]] = []
    dropped = high = 0
    try:
        while len(kept) < episodes:
            ep = _one_episode(env, victim)
            while kept and np.array_equal(ep["s"][0], kept[-1]["s_next"][-1]):
                kept.pop()  # the reader would join `ep` to it: drop the one ending there
                dropped += 1
                if dropped > MAX_DROPS:
                    msg = f"{domain}: {dropped} episodes would merge with their successor"
                    raise DomainError(msg)
            kept.append(ep)
            if tick is not None and len(kept) > high:  # progress counts kept episodes only
                tick(len(kept) - high)
            high = max(high, len(kept))
    finally:
        env.close()
    n = [len(ep["a"]) for ep in kept]
    batch = TransitionBatch(
        domain=spec.name,
        s=np.vstack([ep["s"] for ep in kept]),
        a=np.concatenate([ep["a"] for ep in kept]),
        s_next=np.vstack([ep["s_next"] for ep in kept]),
        r=np.concatenate([ep["r"] for ep in kept]),
        episode=np.repeat(np.arange(len(kept), dtype=np.int64), n),
        step=np.concatenate([np.arange(k, dtype=np.int64) for k in n]),
        terminated=np.concatenate([ep["terminated"] for ep in kept]),
        truncated=np.concatenate([ep["truncated"] for ep in kept]),
        label=np.concatenate([ep["label"] for ep in kept]),
    )
    return Collected(
        batch=batch,
        s_next_true=np.vstack([ep["s_next_true"] for ep in kept]),
        r_true=np.concatenate([ep["r_true"] for ep in kept]),
        dropped=dropped,
        reset_withheld=strategy.withheld if isinstance(strategy, UnperturbedReset) else 0,
    )


def _one_episode(env: AttackedEnv, victim: Victim) -> dict[str, np.ndarray]:
    obs, _ = env.reset()
    s, s_next, a, r, label, term, trunc = [], [], [], [], [], [], []
    s_next_true, r_true = [], []
    done = False
    while not done:
        action = int(victim.act(obs))
        next_obs, reward, terminated, truncated, info = env.step(action)
        if info["executed_action"] != action:  # only state attacks are exported
            raise DomainError("an attack replaced the victim's action: not a set-based attack")
        s.append(np.asarray(obs, dtype=np.float64))
        s_next.append(np.asarray(next_obs, dtype=np.float64))
        a.append(action)
        r.append(float(reward))
        label.append(int(info["attack"].label))
        s_next_true.append(np.asarray(info["obs_true"], dtype=np.float64))
        r_true.append(float(info["reward_true"]))
        term.append(bool(terminated))
        trunc.append(bool(truncated))
        obs = next_obs
        done = bool(terminated or truncated)
    return {
        "s": np.vstack(s),
        "s_next": np.vstack(s_next),
        "a": np.asarray(a, dtype=np.int64),
        "r": np.asarray(r, dtype=np.float64),
        "label": np.asarray(label, dtype=np.int64),
        "terminated": np.asarray(term, dtype=bool),
        "truncated": np.asarray(trunc, dtype=bool),
        "s_next_true": np.vstack(s_next_true),
        "r_true": np.asarray(r_true, dtype=np.float64),
    }


def format_rows(batch: TransitionBatch, *, labelled: bool) -> str:
    """The batch as the authors' text: `s..., a, s'..., r[, label]` a line, full precision."""
    lines = []
    for i in range(len(batch)):
        fields = [repr(float(v)) for v in batch.s[i]]
        fields.append(str(int(batch.a[i, 0])))
        fields += [repr(float(v)) for v in batch.s_next[i]]
        fields.append(repr(float(batch.r[i])))
        if labelled:
            fields.append(str(int(batch.label[i])))
        lines.append(", ".join(fields))
    return "\n".join(lines) + "\n"


def write_paper_file(batch: TransitionBatch, path: str | Path, *, labelled: bool) -> Path:
    """Write `batch` to `path` in the authors' format (clean files: `labelled=False`)."""
    if not labelled and np.any(batch.label != 0):
        raise DomainError(f"{path}: a clean file cannot hold attacked rows")
    if labelled and np.any(batch.label < 0):
        raise DomainError(f"{path}: labels must be >= 0 (set-based attacks only)")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(format_rows(batch, labelled=labelled), encoding="utf-8")
    return path


@dataclass(frozen=True)
class FileExport:
    """One written file and what went into it."""

    path: Path
    attack: str  # "none" for the clean files
    seed: int
    episodes: int
    rows: int
    attacked_rows: int  # label != 0
    zero_delta_rows: int  # label != 0 but the (grid-clipped) perturbation changed nothing
    dropped: int
    reset_withheld: int  # reset observations the attack would have perturbed (shown clean)
    true_return: float  # mean over episodes of the env's true reward


@dataclass
class DomainExport:
    domain: str
    root: Path
    files: list[FileExport] = field(default_factory=list)


def export_domain(
    domain: str,
    root: str | Path,
    *,
    seed: int = 0,
    clean_episodes: int = CLEAN_EPISODES,
    validation_episodes: int = VALIDATION_EPISODES,
    attack_episodes: int = DEFAULT_ATTACK_EPISODES,
    victim: Victim | None = None,
    timed_in_every_folder: bool = False,
    tick: Tick | None = None,
    on_file: Callable[[str], None] | None = None,
) -> DomainExport:
    """Write `<root>/<domain>/w-0.7/...` and `<root>/<domain>/w-0.2/...` (module docstring).

    `tick(n)` is called per episode written; `on_file(name)` before each file is collected.
    """
    spec = get_domain(domain)
    for name, value in (
        ("clean_episodes", clean_episodes),
        ("validation_episodes", validation_episodes),
        ("attack_episodes", attack_episodes),
    ):
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    if victim is None:
        from rlguard.simulators.victims import load_victim

        victim = load_victim(spec.name)
    base = Path(root) / spec.name
    folders = list(MO_FOLDERS)
    main_dir, other_dirs = base / folders[0], [base / f for f in folders[1:]]
    result = DomainExport(domain=spec.name, root=base)

    def one(stem: str, attack: str, episodes: int, folder: Path, file_name: str) -> FileExport:
        file_seed = seed + FILE_SEED_OFFSETS[attack if attack.startswith("mo-") else stem]
        if on_file is not None:
            on_file(f"{spec.name}/{folder.name}/{file_name}")
        strategy = make_attack(attack, spec.name, seed=file_seed, victim=victim)
        got = collect_episodes(victim, spec.name, strategy, episodes, file_seed, tick=tick)
        batch = got.batch
        path = write_paper_file(batch, folder / file_name, labelled=attack != "none")
        attacked = batch.label != 0
        moved = np.any(batch.s_next != got.s_next_true, axis=1)
        rec = FileExport(
            path=path,
            attack=attack,
            seed=file_seed,
            episodes=batch.n_episodes,
            rows=len(batch),
            attacked_rows=int(attacked.sum()),
            zero_delta_rows=int((attacked & ~moved).sum()),
            dropped=got.dropped,
            reset_withheld=got.reset_withheld,
            true_return=float(got.r_true.sum() / batch.n_episodes),
        )
        result.files.append(rec)
        return rec

    one("standard_transitions", "none", clean_episodes, main_dir, CLEAN_FILE)
    one("validation", "none", validation_episodes, main_dir, VALIDATION_FILE)
    timed = [
        one(stem, attack, attack_episodes, main_dir, f"{stem}.txt")
        for stem, attack in ATTACK_FILES.items()
    ]
    one("multiobj", MO_FOLDERS[folders[0]], attack_episodes, main_dir, "multiobj.txt")
    for d in other_dirs:
        d.mkdir(parents=True, exist_ok=True)
        copies = [main_dir / CLEAN_FILE, main_dir / VALIDATION_FILE]
        if timed_in_every_folder:
            copies += [rec.path for rec in timed]
        for src in copies:
            shutil.copyfile(src, d / src.name)
        if not timed_in_every_folder:  # no stale copies from an earlier run with them
            for stem in ATTACK_FILES:
                (d / f"{stem}.txt").unlink(missing_ok=True)
        one("multiobj", MO_FOLDERS[d.name], attack_episodes, d, "multiobj.txt")
    return result
