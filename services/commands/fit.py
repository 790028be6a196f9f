"""`rlguard fit`: Algorithm 1 on recorded clean episodes, its scores, calibrated detectors."""

from __future__ import annotations

import argparse
import itertools
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rlguard.protocol.batch import TransitionBatch
from rlguard.protocol.errors import RlguardError

if TYPE_CHECKING:
    from rlguard.monitor.partition import Partition


def candidate_rules(given: tuple[str, ...] | None, policy_independent: bool
                    ) -> tuple[str, ...]:
    """The rules given, or the default set for the kind of partition."""
    from rlguard.monitor.fitting import DEFAULT_RULES, POLICY_INDEPENDENT_RULES

    if given is not None:
        return given
    return POLICY_INDEPENDENT_RULES if policy_independent else DEFAULT_RULES


#: Held-out episodes for the catch limits: enough for a 90% coverage to mean something, few
#: enough that the bisection (~7 scorings of 15 rows an episode, per dimension and kind)
#: stays a small part of the fit.
CATCH_EPISODES = 200


def _rules(text: str) -> tuple[str, ...]:
    from rlguard.monitor.errors import MonitorError
    from rlguard.monitor.rules import make_rule

    names = tuple(v.strip() for v in text.split(",") if v.strip())
    if not names:
        raise argparse.ArgumentTypeError("expected comma-separated rule labels")
    try:
        return tuple(make_rule(n).label for n in names)
    except MonitorError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _scores(text: str) -> tuple[str, ...]:
    from rlguard.monitor.scores import SCORE_NAMES

    names = tuple(dict.fromkeys(v.strip() for v in text.split(",") if v.strip()))
    bad = [n for n in names if n not in SCORE_NAMES]
    if not names or bad:
        msg = f"expected comma-separated scores among {', '.join(SCORE_NAMES)}, got {text!r}"
        raise argparse.ArgumentTypeError(msg)
    return names


def register(subparsers: Any) -> None:
    from rlguard.monitor.fitting import DEFAULT_RULES, POLICY_INDEPENDENT_RULES, FitConfig
    from rlguard.services.arguments import detector_name

    defaults = FitConfig()
    p = subparsers.add_parser(
        "fit",
        help="fit a partition (Algorithm 1), its scores and calibrated detectors on clean episodes",
        description=(
            "Fit k-means over clean transitions <s, a, s', r> with the radii of eq. 6, the "
            "cluster-shape and dynamics scores on the same rows; on held-out clean episodes "
            "(split by episode) set each score's clean reference and each detector's threshold "
            "for a false-halt rate per episode, and choose the deployed detector on synthetic "
            "perturbations of clean episodes."
        ),
    )
    p.add_argument("--data", type=Path, action="append", default=[],
                   help="clean transitions: a batch (.npz) or a recording (.mcap); repeatable:"
                   " the batches are joined, episodes numbered on (e.g. a mixture of behaviours)")
    p.add_argument("--minari", action="append", default=[], metavar="DATASET_ID",
                   help="clean transitions from a local Minari dataset (its every episode; "
                   "MINARI_DATASETS_PATH says where they live; needs rlguard[minari]); "
                   "repeatable, joined after the --data batches")
    p.add_argument("--run-id", default=None, help="the run to fit on, if a recording has several")
    p.add_argument("--k", type=int, default=defaults.k, help=f"clusters (default {defaults.k})")
    p.add_argument("--seed", type=int, default=defaults.seed, help="k-means and split seed")
    p.add_argument(
        "--holdout-fraction",
        type=float,
        default=0.5,
        help="fraction of clean EPISODES held out for references and thresholds (default 0.5)",
    )
    p.add_argument(
        "--target-rate",
        type=float,
        default=defaults.target_rate,
        help=f"false halts per clean episode to calibrate for (default {defaults.target_rate})",
    )
    p.add_argument("--rules", type=_rules, default=None,
                   help=f"candidate rules (default {','.join(DEFAULT_RULES)}; with "
                        f"--policy-independent {','.join(POLICY_INDEPENDENT_RULES)}: no rule "
                        "of unbounded memory, which adds up an unseen agent's steady misfit)")
    p.add_argument("--scores", type=_scores, default=defaults.scores,
                   help=f"candidate scores (default {','.join(defaults.scores)}; `combined` "
                        "pools centroid, mahalanobis and dynamics, `physics` dynamics and "
                        "displacement, which is fitted only where moves are discrete, a "
                        "grid's); a partition for any policy uses the physics-testing ones, "
                        "physics,dynamics")
    p.add_argument("--policy-independent", action="store_true",
                   help="record that the partition serves any policy of the domain (fitted on "
                        "a mixture of behaviours): a monitor then does not warn about a policy "
                        "it was not fitted on; each --data batch is one behaviour, left out of "
                        "the thresholds in turn when the deployed rule is chosen")
    p.add_argument("--deploy", type=detector_name, default=None,
                   help="deploy this detector instead of choosing one on synthetic perturbations")
    p.add_argument("--strict", action="store_true",
                   help="refuse (exit 2, no file written) when the deployed detector's threshold "
                        "episodes cannot resolve the target rate; without it, a loud warning")
    p.add_argument("--no-reward", action="store_true", help="leave the reward column out")
    p.add_argument("--scaling", choices=("raw", "standard"), default=defaults.scaling)
    p.add_argument("--n-init", type=int, default=defaults.n_init, help="k-means restarts")
    p.add_argument("--max-iter", type=int, default=defaults.max_iter,
                   help="k-means iterations per restart")
    p.add_argument("--env-id", default=None, help="env id to record (default: the batch's domain)")
    p.add_argument("--out", required=True, type=Path, help="partition file to write (.npz)")
    p.add_argument("--choose", choices=("synthetic", "minimax"), default="synthetic",
                   help="how the deployed detector is chosen: `synthetic` (default) detects "
                   "most synthetic perturbations; `minimax`: among the candidates whose "
                   "threshold holds out of sample, the one whose worst case is smallest (the "
                   "largest persistent offset, then drift, a state dimension can carry "
                   "uncaught for 10 steps, on --catch-episodes held-out episodes; "
                   "rlguard.monitor.sensitivity, docs/attacks.md)")
    p.add_argument("--catch-episodes", type=int, default=CATCH_EPISODES, metavar="N",
                   help="held-out episodes on which to measure the deployed detector's "
                   "smallest caught offset and drift per state dimension "
                   "(rlguard.monitor.sensitivity;"
                   f" default {CATCH_EPISODES}, 0: skip)")
    p.set_defaults(func=run)


class _EpochBar:
    """A progress bar over the forward model's epochs (training stops early: the bar ends at
    the epoch it stopped at), on stderr, only where a terminal shows it."""

    def __init__(self) -> None:
        self._bar: Any = None

    def __enter__(self) -> _EpochBar:
        return self

    def update(self, epoch: int, max_epochs: int, val_mse: float) -> None:
        if self._bar is None:
            from tqdm import tqdm

            self._bar = tqdm(total=max_epochs, desc="rlguard fit: forward model epochs",
                             file=sys.stderr, disable=not sys.stderr.isatty(), leave=False)
        self._bar.update(epoch - self._bar.n)
        self._bar.set_postfix(val_mse=f"{val_mse:.3g}", refresh=False)

    def say(self, line: str) -> None:
        """A phase's line: the epochs' bar (if any) ends first, so the line has its own."""
        self.close()
        print(line, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __exit__(self, *exc: object) -> None:
        self.close()


def run(args: argparse.Namespace) -> int:
    from rlguard.monitor.features import TransitionLayout
    from rlguard.monitor.fitting import FitConfig, fit_monitor
    from rlguard.monitor.splits import episode_masks
    from rlguard.simulators.spaces import SPACES_KEY

    try:
        if not 0.0 < args.holdout_fraction < 1.0:
            msg = f"--holdout-fraction must be in (0, 1), got {args.holdout_fraction}"
            raise RlguardError(msg)
        if not 0.0 < args.target_rate < 1.0:
            msg = f"--target-rate must be in (0, 1), got {args.target_rate}"
            raise RlguardError(msg)
        if args.catch_episodes < 0:
            msg = f"--catch-episodes must be >= 0, got {args.catch_episodes}"
            raise RlguardError(msg)
        if args.choose == "minimax" and (args.deploy is not None or not args.catch_episodes):
            msg = "--choose minimax needs --catch-episodes > 0 and no --deploy"
            raise RlguardError(msg)
        if args.k < 1:
            msg = f"--k must be >= 1, got {args.k}"
            raise RlguardError(msg)
        if not args.data and not args.minari:
            raise RlguardError("no clean data: give --data PATH or --minari DATASET_ID")
        batch, behaviour = _load(args.data, args.run_id, args.minari)
        layout = TransitionLayout(batch.state_dim, include_reward=not args.no_reward,
                                  action_dim=batch.action_dim)
        X = layout.from_batch(batch)
        _warn_if_repetitive(X, batch.episode)
        fit_mask, hold_mask = episode_masks(
            batch.episode, (1 - args.holdout_fraction, args.holdout_fraction), args.seed
        )
        config = FitConfig(k=args.k, seed=args.seed, scaling=args.scaling, n_init=args.n_init,
                           max_iter=args.max_iter, target_rate=args.target_rate,
                           scores=args.scores,
                           rules=candidate_rules(args.rules, args.policy_independent),
                           deploy=args.deploy)
        t0 = time.perf_counter()
        # The env's spaces, when the batch knows them: a client checks its env against them.
        meta = {key: batch.meta[key] for key in (SPACES_KEY,) if key in batch.meta}
        meta.update({"data": ", ".join([*(p.name for p in args.data),
                                         *(f"minari:{d}" for d in args.minari)]),
                     "episodes": int(batch.n_episodes), "policies": list(batch.policies),
                     "policy_specific": not args.policy_independent})
        with _EpochBar() as epochs:
            partition = fit_monitor(
                X[fit_mask], batch.episode[fit_mask], X[hold_mask], batch.episode[hold_mask],
                layout=layout, env_id=args.env_id or batch.domain, config=config, meta=meta,
                progress=lambda m: epochs.say(f"rlguard fit: {m} ..."),
                # A mixture's batches are its behaviours: the choice leaves each one out in turn.
                groups=behaviour[hold_mask] if args.policy_independent else None,
                on_epoch=epochs.update,
            )
        if args.choose == "minimax":
            partition = _choose_minimax(partition, X[hold_mask], batch.episode[hold_mask],
                                        args.catch_episodes)
        seconds = time.perf_counter() - t0
        deployed = partition.calibrated(partition.deployed)
        if args.strict and deployed is not None and not deployed.resolved:
            behaviour = extrapolated_behaviour(partition)
            why = (f"{deployed.episodes} threshold episodes cannot resolve the target rate "
                   f"{args.target_rate:g} (needs at least {_episodes_needed(args.target_rate)})"
                   ) if behaviour is None else (
                f"behaviour {behaviour}'s threshold episodes cannot resolve the rate a "
                "full-length episode of it needs at the target")
            msg = f"{why}: collect more clean episodes or raise --holdout-fraction; nothing written"
            raise RlguardError(msg)
        partition.save(args.out)
    except RlguardError as exc:
        print(f"rlguard fit: error: {exc}", file=sys.stderr)
        return 2
    _report(partition, args, layout, fit_mask, hold_mask, batch, seconds)
    if args.catch_episodes:
        _report_catch(partition, X[hold_mask], batch.episode[hold_mask], args.catch_episodes)
    return 0


def _choose_minimax(partition: Any, X: np.ndarray, episode: np.ndarray, n_episodes: int
                    ) -> Any:
    """The partition with the minimax detector deployed (`monitor.sensitivity.minimax_choice`
    on the first `n_episodes` held-out episodes); the synthetic choice and every admissible
    candidate's limits are kept in `selection`."""
    from dataclasses import replace

    from rlguard.monitor.sensitivity import minimax_choice

    rows, ep = catch_rows(X, episode, n_episodes)
    print("rlguard fit: minimax choice (catch limits of every admissible candidate) ...",
          file=sys.stderr, flush=True)
    best, limits = minimax_choice(partition, rows, ep)
    if best is None:
        print("rlguard fit: warning: no candidate's threshold holds out of sample; the "
              "synthetic choice stays deployed", file=sys.stderr, flush=True)
        return partition
    selection = {**partition.selection, "deployed": best, "synthetic_choice": partition.deployed,
                 "chosen_by": "minimax: among candidates whose threshold holds out of sample, "
                              "the smallest largest uncaught persistent offset, then drift",
                 "minimax": {n: lim.to_dict() for n, lim in limits.items()}}
    return replace(partition, deployed=best, selection=selection)


def _episodes_needed(rate: float) -> int:
    """Clean threshold episodes n for which an order statistic resolves `rate`:
    ceil((1 - rate)(n + 1)) <= n."""
    import math

    n = 1
    while math.ceil((1.0 - rate) * (n + 1)) > n:
        n += 1
    return n


def catch_rows(X: np.ndarray, episode: np.ndarray, n_episodes: int
               ) -> tuple[np.ndarray, np.ndarray]:
    """The rows of the first `n_episodes` episodes (in stream order) of held-out clean data."""
    first = np.unique(episode, return_index=True)[1]
    keep = np.isin(episode, episode[np.sort(first)[:n_episodes]])
    return X[keep], episode[keep]


def _report_catch(partition: Any, X: np.ndarray, episode: np.ndarray, n_episodes: int) -> None:
    """What the deployed detector misses: the smallest persistent offset and drift per state
    dimension it catches within 10 steps, in clean-std units, on held-out clean episodes (the
    attack budget an undetected detector-aware attacker has; docs/attacks.md)."""
    from rlguard.monitor.detector import Detector
    from rlguard.monitor.errors import MonitorError
    from rlguard.monitor.sensitivity import CATCH_GRID, catch_limits

    if partition.deployed is None:
        return
    rows, ep = catch_rows(X, episode, n_episodes)
    t0 = time.perf_counter()
    try:
        limits = catch_limits(Detector(partition), rows, ep)
    except MonitorError as exc:
        print(f"  catch limits not measured: {exc}")
        return
    print("\n".join("  " + line for line in limits.lines())
          + f"\n  ({time.perf_counter() - t0:.1f} s; never: not caught even at "
          f"{CATCH_GRID[-1]:g} clean std; sigma: the held-out rows' s' std)")


#: Below this share of distinct rows the clean data is one trace replayed (a deterministic
#: agent in a deterministic env): any deviation, sensor noise included, looks like an attack.
_MIN_DISTINCT_SHARE = 0.5


def _warn_if_repetitive(X: np.ndarray, episode: np.ndarray) -> None:
    n_distinct = len(np.unique(X, axis=0))
    if n_distinct >= _MIN_DISTINCT_SHARE * len(X):
        return
    ids, starts = np.unique(episode, return_index=True)
    bounds = [*np.sort(starts).tolist(), len(X)]
    traces = {X[a:b].tobytes() for a, b in itertools.pairwise(bounds)}
    print(f"rlguard fit: warning: only {n_distinct} of {len(X)} clean transitions are distinct"
          f" ({len(traces)} distinct episodes of {len(ids)}): the partition will flag any"
          " deviation from them, the smallest sensor noise included. Collect the deployment's"
          " expected sensor noise (rlguard collect --obs-noise SIGMA) or varied starts.",
          file=sys.stderr, flush=True)


def _load(
    paths: list[Path], run_id: str | None, minari_ids: list[str] | None = None
) -> tuple[TransitionBatch, np.ndarray]:
    """The clean batches (or recordings, then Minari datasets) joined in order, episodes
    numbered on, and the index of the batch each row comes from."""
    from rlguard.services.recording import load_batch

    sources: list[tuple[Path | str, Any]] = [
        (path, lambda path=path: load_batch(path, run_id)) for path in paths]
    sources += [(f"minari:{d}", lambda d=d: _load_minari(d)) for d in minari_ids or ()]
    parts, first = [], 0
    for path, load in sources:
        part = load()
        attacked = int(np.count_nonzero(part.label))
        if attacked:
            msg = f"{path}: {attacked} rows carry a nonzero label; fit needs clean episodes"
            raise RlguardError(msg)
        parts.append(part.renumbered(first))
        first += part.n_episodes
    behaviour = np.concatenate([np.full(len(p.episode), i, dtype=np.int64)
                                for i, p in enumerate(parts)])
    return (parts[0] if len(parts) == 1 else TransitionBatch.concatenate(parts)), behaviour


def _load_minari(dataset_id: str) -> TransitionBatch:
    try:
        from rlguard.services.integrations.minari import load_minari
    except ImportError as exc:  # the optional extra is not installed
        raise RlguardError(str(exc)) from exc
    return load_minari(dataset_id)


def _report(partition: Any, args: argparse.Namespace, layout: Any, fit_mask: Any,
            hold_mask: Any, batch: TransitionBatch, seconds: float) -> None:
    st = partition.fit_stats
    n_fit_ep = len(np.unique(batch.episode[fit_mask]))
    print(f"partition {partition.partition_id} -> {args.out}  ({seconds:.1f} s)")
    print(f"  env {partition.env_id}, layout {layout.describe()}, scaling {args.scaling}")
    kind = "policy-specific" if partition.meta["policy_specific"] else "policy-independent"
    print(f"  {kind}, fitted on {len(batch.policies)} recorded behaviour(s)")
    print(f"  fit on {st.n_train} transitions ({n_fit_ep} episodes, {st.n_distinct} distinct)")
    capped = " (capped: k exceeds the distinct rows)" if st.capped else ""
    print(f"  k requested {st.k_requested}, used {st.k_used}{capped}; inertia {st.inertia:.4g}")
    sel = partition.selection
    chose = (f", {sel['selection_episodes']} others to choose the deployed detector"
             if sel.get("disjoint") else "")
    print(f"  held out {len(np.unique(batch.episode[hold_mask]))} episodes: "
          f"{sel.get('reference_episodes', '-')} for the scores' references, "
          f"{sel.get('threshold_episodes', '-')} for thresholds at {args.target_rate:g} false "
          f"halts per episode{chose}")
    cands = sel.get("candidates", {})
    by_behaviour = any("behaviour_false_halt_rates" in r for r in cands.values())
    extra = f" {'halvings':>8} {'leave-1-out mean':>16} {'max':>6}  per behaviour" if (
        by_behaviour) else ""
    print(f"  {'detector':28} {'threshold':>10} {'resolved':>8} {'halted':>7} {'bound95':>7} "
          f"{'synthetic det':>13} {'delay':>6}{extra}")
    for cal in partition.detectors:
        row = cands.get(cal.name, {})
        det = row.get("mean_detection")
        delay = row.get("mean_delay")
        mark = " <- deployed" if cal.name == partition.deployed else ""
        rates = ""
        if by_behaviour and "behaviour_false_halt_rates" in row:
            per = " ".join(f"{float(v):.3f}" for v in row["behaviour_false_halt_rates"].values())
            rates = (f" {row['cv_false_halt_rate']:8.4f} {row['behaviour_false_halt_mean']:16.4f}"
                     f" {row['behaviour_false_halt_max']:6.3f}  {per}")
        print(f"  {cal.name:28} {cal.threshold:10.4g} {cal.resolved!s:>8} "
              f"{cal.halted:>3}/{cal.episodes:<3} {cal.rate_bound:7.4f} "
              f"{'-' if det is None else f'{det:.3f}':>13} "
              f"{'-' if delay is None else f'{delay:.1f}':>6}{rates}{mark}")
    _report_full_length(partition)
    _report_rate(partition, args.target_rate)


def _report_full_length(partition: Partition) -> None:
    """How far the thresholds of a fit for any policy were raised so that an episode of the
    longest length holds the rate under every behaviour (monitor/fitting.py, 5), and whether
    the threshold that binds is one the tail model extrapolated."""
    full = partition.selection.get("full_length")
    cal = partition.calibrated(partition.deployed)
    if not full or cal is None:
        return
    steps = ", ".join(f"{g}: {float(v):.0f}" for g, v in full["behaviour_episode_steps"].items())
    per = full["thresholds"][cal.name]
    worst = max(per, key=per.get)
    extrapolated = extrapolated_behaviour(partition)
    print(f"  every threshold holds a {full['episode_steps']}-step episode of each behaviour "
          f"(mean episode steps {steps}): {cal.name} "
          f"{full['pooled_thresholds'][cal.name]:.4g} on the pooled episodes, "
          f"{cal.threshold:.4g} deployed (behaviour {worst}: {per[worst]:.4g})")
    if extrapolated is not None:
        print(f"rlguard fit: WARNING: the deployed threshold is behaviour {extrapolated}'s "
              f"full-length one, extrapolated by the tail model from its "
              f"{full['behaviour_episodes'][extrapolated]} "
              f"threshold episodes (too few for the rate a {full['episode_steps']}-step episode "
              "needs at its episodes' length); the 95% bound below covers the threshold "
              "episodes at their own lengths", file=sys.stderr)


def extrapolated_behaviour(partition: Partition) -> str | None:
    """The behaviour whose full-length threshold, extrapolated by the tail model, is the
    deployed one (monitor/fitting.py, 5); None where the deployed threshold is not such."""
    full = partition.selection.get("full_length")
    cal = partition.calibrated(partition.deployed)
    if not full or cal is None:
        return None
    per = full["thresholds"][cal.name]
    worst = max(per, key=per.get)
    binds = per[worst] >= cal.threshold and not full["resolved"][cal.name][worst]
    return worst if binds else None


def _report_rate(partition: Partition, target: float) -> None:
    """The deployed detector's promise: target, threshold episodes, resolved, 95% bound; a loud
    warning on stderr when the data cannot support the target."""
    cal = partition.calibrated(partition.deployed)
    if cal is None:
        return
    print(f"  deployed {cal.name}: calibrated for {target:g} false halts per clean episode on "
          f"{cal.episodes} threshold episodes (resolved {cal.resolved}; {cal.halted} halted); "
          f"rate <= {cal.rate_bound:.4f} at 95% confidence")
    if not partition.selection.get("disjoint", True):
        print("  note: the deployed detector was given (--deploy) or too few episodes to split; "
              "its threshold episodes made no choice")
    needed = _episodes_needed(target)
    if not cal.resolved and extrapolated_behaviour(partition) is None:
        print(f"rlguard fit: WARNING: {cal.episodes} threshold episodes cannot resolve the target "
              f"{target:g} (needs at least {needed}): the threshold comes from a tail model of the "
              f"clean maxima, and the data support only a rate <= {cal.rate_bound:.4f} (95%); "
              "collect more clean episodes or raise --holdout-fraction (--strict refuses)",
              file=sys.stderr)
    elif cal.rate_bound > 3 * target:
        print(f"rlguard fit: WARNING: the deployed rate is bounded only by {cal.rate_bound:.4f} "
              f"at 95% confidence ({cal.episodes} threshold episodes), over 3x the target "
              f"{target:g}; more clean episodes tighten it", file=sys.stderr)
