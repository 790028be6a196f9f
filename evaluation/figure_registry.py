"""Every figure README.md and docs/ publish: name -> the command that writes it, its tables.

To publish a figure: register it here (a command writing JSON to `{out}`, how its records read
from that JSON when it is not already a list of flat records, and its tables), run
`python -m rlguard.evaluation.figures make NAME`, put `<!-- figure:NAME -->` and
`<!-- /figure:NAME -->` on their own lines where the table goes (`figure:NAME:VIEW` for
another of its tables), run `python -m rlguard.evaluation.figures render`, and commit both the
document and `docs/figures/NAME.json`. `minutes` is what `make figures` should expect on 2
shared cores: the `seconds` of the figure's last run (its JSON's `meta`) rounded up with about
20% to spare; `tests/unit/test_figures.py` fails when the two drift far apart.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import partial
from typing import Any

from rlguard.evaluation.figures import Column, Figure, FigureError, Record, Table, as_records
from rlguard.evaluation.pool_transfer import (
    DEFAULT_POOL_ATTACKS,
    halts_cell,
    pool_tables,
    stopped_cell,
)
from rlguard.evaluation.report import AUC_TABLE, DETECTION_TABLE, summary_records
from rlguard.evaluation.transfer import attack_cell, false_halts_cell, transfer_table
from rlguard.simulators.attacks.evaluate import drop_cell, steps_cell


def number(v: float) -> str:
    """A measured figure as people read it: whole numbers, thousands separated, from 100 on;
    one decimal from 10; three below (a ratio against a target of 1.01 needs them)."""
    if v == int(v) or abs(v) >= 100:
        return f"{v:,.0f}"
    return f"{v:.1f}" if abs(v) >= 10 else f"{v:.3f}"


def _value(r: Mapping[str, Any]) -> str:
    unit = "" if r["unit"] == "ratio" else r["unit"]
    return f"{number(r['value'])} {unit}".rstrip()


def _spread(r: Mapping[str, Any]) -> str:
    """min - max over a figure's rounds (`benchmarks/run.py --rounds`); blank if measured once."""
    if "min" not in r:
        return ""
    return f"{number(r['min'])} - {number(r['max'])}"


def _verdict(r: Mapping[str, Any]) -> str:
    return "met" if r["met"] else "**missed**"


FIGURES: dict[str, Figure] = {}


def stored_figure(name: str, script: str, **spec: Any) -> Figure:
    """A figure read from what the repository stores (partitions, checkpoints) by
    `benchmarks/<script>.py --json OUT` (`benchmarks/stored_figure.py`): under a minute."""
    return Figure(name=name, command=("python", f"benchmarks/{script}.py", "--json", "{out}"),
                  minutes=1, **spec)


def register(figure: Figure) -> Figure:
    if figure.name in FIGURES:
        raise ValueError(f"figure {figure.name!r} registered twice")
    FIGURES[figure.name] = figure
    return figure


register(Figure(
    name="bench",
    command=("python", "benchmarks/run.py", "--json", "{out}"),
    minutes=4,  # every figure in 3 rounds
    doc="docs/performance.md: every performance figure against its baseline of the same run",
    fields=("name", "value", "unit"),
    tables={
        # The value is the median of the rounds; the spread their min - max.
        "": Table((Column("record", "`{name}`"), Column("median", _value, right=True),
                   Column("spread", _spread, right=True), Column("target", "{target}"),
                   Column("verdict", _verdict)),
                  where=lambda r: "target" in r),
        "values": Table((Column("record", "`{name}`"), Column("median", _value, right=True),
                         Column("spread", _spread, right=True)),
                        where=lambda r: "target" not in r),
    },
))

register(Figure(
    name="transfer",
    command=("rlguard", "transfer", "--json", "{out}"),
    minutes=4,
    doc="docs/transfer.md: every partition beside every victim, uniform and MO attacks",
    fields=("domain", "partition", "victim", "detector", "false_halts_per_100", "attacks"),
    tables={
        "": transfer_table(("uniform", "mo-0.2", "mo-0.7")),
        # One row per victim: the clean episodes are the same for both partitions of a domain.
        # README: each policy-independent partition beside the agents it never saw.
        "held-out": Table((
            Column("domain", "{domain}"), Column("partition", "{partition}"),
            Column("detector", "`{detector}`"), Column("held-out victim", "{victim}"),
            Column("false halts /100 [95% CI]", false_halts_cell, right=True),
            *(Column(f"{a} det. (delay)", partial(attack_cell, attack=a), right=True)
              for a in ("uniform", "mo-0.2", "mo-0.7"))),
            where=lambda r: not r["policy_specific"] and r["victim_seen_in_fit"] is False),
        "returns": Table((Column("domain", "{domain}"), Column("victim", "{victim}"),
                          Column("clean return (200 ep.)", "{clean_return:.1f}", right=True)),
                         where=lambda r: r["policy_specific"]),
    },
))

register(Figure(
    name="transfer-stq",
    command=("rlguard", "transfer", "--attacks", "strategic", "qvalue", "--json", "{out}"),
    minutes=2,
    doc="docs/transfer.md: the same pairs under the strategic and Q-value attacks",
    fields=("domain", "partition", "victim", "detector", "false_halts_per_100", "attacks"),
    tables={"": transfer_table(("strategic", "qvalue"))},
))


def _paper_evaluation(name: str, command: tuple[str, ...], minutes: float, doc: str) -> None:
    """A run of `rlguard paper-data` on a tree in the authors' format: its detection and AUC
    tables."""
    register(Figure(
        name=name, command=command, minutes=minutes, doc=doc, records=summary_records,
        fields=("folder", "attack", "deployed", "detection", "false_halts_per_100"),
        tables={"": DETECTION_TABLE, "auc": AUC_TABLE},
    ))


_paper_evaluation(
    "paper-data",
    ("rlguard", "paper-data", "../shared/paper-data", "--json", "{out}", "--elbow-runs", "0"),
    2, "docs/evaluation.md: the paper's evaluation on the authors' published data "
        "(../shared/paper-data, GPL-3.0, read in place: only our figures are committed)")
_paper_evaluation(
    "simulated", ("python", "benchmarks/simulated.py", "--json", "{out}"), 9,
    "docs/evaluation.md: the paper's evaluation on our four simulators (rlguard "
    "simulate-data --validation-episodes 400, then rlguard paper-data)")

register(Figure(
    name="attack-table",
    command=("rlguard", "attack-table", "--json", "{out}", "--episodes", "20"),
    minutes=2,
    doc="docs/attacks.md: what each attack costs each shipped victim (true return, paired drop)",
    fields=("domain", "attack", "clean_return", "attacked_return", "return_drop", "hurts"),
    tables={"": Table((
        Column("domain", "{domain}"), Column("attack", "{attack}"),
        Column("clean return", "{clean_return:.2f}", right=True),
        Column("attacked return", "{attacked_return:.2f}", right=True),
        Column("drop +- se", drop_cell, right=True),
        Column("hurts", lambda r: "yes" if r["hurts"] else "no"),
        Column("fraction attacked", "{attacked_fraction:.3f}", right=True),
        Column("steps/episode (grid: to goal, goal reached)", steps_cell),
    ))},
))

def _recovered_cell(r: Mapping[str, Any]) -> str:
    if r.get("adaptive") or r["meets_bar"]:  # the bar names the paper attacks
        return f"{r['recovered_return']:.1f}"
    return f"{r['recovered_return']:.1f} **(< 90%)**"


def _recovery_attack(r: Mapping[str, Any]) -> str:
    return f"{r['attack']} (eps {r['epsilon']:g})" if r.get("adaptive") else str(r["attack"])


def _recovery_bar(r: Mapping[str, Any]) -> str:
    """Judged for the paper's attacks (and FGSM/PGD); an adaptive row says where it stands."""
    if r.get("adaptive"):
        return f"{'yes' if r['meets_bar'] else 'no'} (not judged)"
    return "yes" if r["meets_bar"] else "**no**"


register(Figure(
    name="recovery",
    # Seed 93000 was never used for a choice (the mechanism was chosen on the table's 20000).
    command=("rlguard", "attack-table", "--recover", "--json", "{out}", "--episodes", "50",
             "--seed", "93000", "--plot", "docs/img/recovery.png"),
    minutes=20,
    doc="docs/recovery.md: per domain and attack (the paper's, FGSM/PGD, the adaptive ones at "
        "eps 0.5), clean / unguarded / halted / recovered return on paired episodes "
        "(on_alarm=recover against today's halt)",
    fields=("domain", "attack", "episodes", "clean_return", "unguarded_return", "halted_return",
            "recovered_return", "meets_bar", "clean_identical"),
    tables={"": Table((
        Column("domain", "{domain}"), Column("attack", _recovery_attack),
        Column("clean", "{clean_return:.1f}", right=True),
        Column("unguarded", "{unguarded_return:.1f}", right=True),
        Column("halted", "{halted_return:.1f}", right=True),
        Column("recovered", _recovered_cell, right=True),
        Column(">= 90% of clean", _recovery_bar),
        Column("halts/ep (halt -> recover)",
               "{halts_per_episode:.2f} -> {recover_halts_per_episode:.2f}"),
        Column("reconstructed / steps", "{reconstructed_steps:.1f} / {steps:.1f}", right=True),
        Column("wrong actions", "{wrong_action_fraction:.3f}", right=True),
        Column("clean identical", lambda r: "yes" if r["clean_identical"] else "**no**"),
    ))},
))


for _domain in ("grid", "cartpole", "mountaincar", "acrobot"):
    register(Figure(
        name=f"pool-{_domain}",
        command=("rlguard", "pool", "--partition", f"monitor/partitions/{_domain}.npz",
                 "--partition", f"monitor/partitions/{_domain}-any.npz", "--json", "{out}",
                 "--png", f"docs/img/pool_{_domain}.png"),
        minutes=1,
        doc="docs/agent-pool.md: the shipped partitions beside the validation, test and unseen "
            "pools, each apart",
        fields=("row", "domain", "partition", "pool", "false_halts", "clean_episodes", "attacks"),
        tables=pool_tables(DEFAULT_POOL_ATTACKS),
    ))


def adaptive_rows(raw: Any) -> list[Record]:
    """`attack-table --adaptive`'s cells, one row a (domain, partition, attack): its cells by
    epsilon (the table reads across budgets)."""
    cells = as_records(raw)
    rows: dict[tuple[str, str, str], Record] = {}
    for c in cells:
        key = (c["domain"], c["partition"], c["attack"])
        row = rows.setdefault(key, {k: c[k] for k in ("domain", "partition", "detector",
                                                      "attack", "clean_return", "episodes",
                                                      "kappa")} | {"cells": []})
        row["cells"].append(c)
    for row in rows.values():
        row["cells"].sort(key=lambda c: c["epsilon"])
    return list(rows.values())


def _damage_cell(r: Mapping[str, Any], epsilon: float) -> str:
    """unguarded -> undetected damage (detection rate); bold where judged and over the bar."""
    from rlguard.evaluation.adaptive import DAMAGE_BAR

    cell = next((c for c in r["cells"] if c["epsilon"] == epsilon), None)
    if cell is None:
        return "-"
    text = (f"{cell['unguarded_damage']:+.2f} → {cell['undetected_damage']:+.2f} "
            f"({cell['detection_rate']:.0%})")
    return f"**{text}**" if cell["judged"] and cell["undetected_damage"] > DAMAGE_BAR else text


ADAPTIVE_EPS = (0.02, 0.05, 0.1, 0.2, 0.5)

register(Figure(
    name="adaptive",
    command=("rlguard", "attack-table", "--adaptive", "--json", "{out}", "--episodes", "10",
             "--eps", *(str(e) for e in ADAPTIVE_EPS), "--plot", "docs/img/adaptive.png"),
    minutes=12,
    doc="docs/attacks.md: detector-aware attackers, damage unguarded without stealth and "
        "undetected while guarded, per domain, partition, attack and budget",
    records=adaptive_rows,
    fields=("domain", "partition", "detector", "attack", "clean_return", "cells"),
    tables={"": Table((
        Column("domain", "{domain}"), Column("partition", "{partition}"),
        Column("detector", "`{detector}`"), Column("attack", "{attack}"),
        Column("clean return", "{clean_return:.1f}", right=True),
        *(Column(f"eps {e:g}", partial(_damage_cell, epsilon=e), right=True)
          for e in ADAPTIVE_EPS),
    ))},
))


def _fresh_pvalues(r: Mapping[str, Any]) -> str:
    """Per base score, the share of fresh per-step p-values below 0.01 (1% if calibrated)."""
    return ", ".join(f"{s} {100 * v['p<0.01']:.2f}%" for s, v in r["p_values"].items())


register(Figure(
    name="fresh-halts",
    command=("python", "benchmarks/fresh_halts.py", "--episodes", "400", "--seed", "77000",
             "--json", "{out}"),
    minutes=1,
    doc="docs/calibration.md: every shipped partition on fresh clean episodes of its domain's "
        "shipped victim beside the 95% rate bound its fit printed",
    fields=("file", "deployed", "halted", "episodes", "ci95_per_100", "bound95_per_100",
            "p_values"),
    tables={"": Table((
        Column("file", "`{file}`"), Column("deployed", "{deployed}"),
        Column("halted", "{halted}/{episodes}", right=True),
        Column("per 100 [95% CI]", lambda r: f"{r['per_100']:.2f} [{r['ci95_per_100'][0]:.2f}, "
                                             f"{r['ci95_per_100'][1]:.2f}]", right=True),
        Column("fit's 95% bound per 100", "{bound95_per_100:.2f}", right=True),
        Column("threshold episodes", "{threshold_episodes}", right=True),
        Column("per-step p < 0.01", _fresh_pvalues),
    ))},
))


register(Figure(
    name="own-fit",
    command=("python", "benchmarks/own_fit.py", "--json", "{out}"),
    minutes=6,
    doc="docs/calibration.md: the test pool's learned agents, each with its own partition "
        "(rlguard collect --episodes 400, rlguard fit --k 1024), on fresh clean and attacked "
        "episodes",
    fields=("domain", "victim", "deployed", "false_halts", "clean_episodes", "bound95_per_100",
            "attacks"),
    tables={"": Table((
        Column("domain", "{domain}"), Column("agent (test pool)", "{victim}"),
        Column("deployed", "`{deployed}`"),
        Column("threshold episodes", "{threshold_episodes}", right=True),
        Column("fit's 95% bound /100", "{bound95_per_100:.2f}", right=True),
        Column("fresh clean halts [95% CI /100]", halts_cell, right=True),
        *(Column(f"{a} stopped (median delay)", partial(stopped_cell, attack=a), right=True)
          for a in DEFAULT_POOL_ATTACKS),
    ))},
))


def _target_cell(r: Mapping[str, Any]) -> str:
    return "" if r["target"] is None else f"{r['comparison']} {r['target']:g}"


def _met_cell(r: Mapping[str, Any]) -> str:
    return {True: "met", False: "**missed**", None: ""}[r["met"]]


RELIABILITY_TABLE = Table((
    Column("figure", "`{name}`"), Column("value", lambda r: f"{r['value']:g}", right=True),
    Column("unit", "{unit}"), Column("target", _target_cell), Column("", _met_cell),
))

for _suite, _minutes, _doc in (
        ("security", 3, "docs/security.md: attacks of someone who knows the monitor (issue 18)"),
        ("faults", 2, "docs/security.md: forgery, monitor loss, router restart, fuzz, load"),
        ("pool", 1, "docs/scale-out.md: the monitor pool's failover (issue 22)")):
    register(Figure(
        name=f"reliability-{_suite}",
        command=("python", "benchmarks/reliability.py", "--only", _suite, "--report",
                 "--json", "{out}"),
        minutes=_minutes, doc=_doc, fields=("name", "value", "unit", "target", "met"),
        tables={"": RELIABILITY_TABLE},
    ))

def _limits(r: Mapping[str, Any], kind: str) -> str:
    return " / ".join("never" if v is None else f"{v:.3g}" for v in r[kind])


register(Figure(
    name="catch-limits",
    command=("python", "-m", "rlguard.evaluation.catch", "--json", "{out}"),
    minutes=1,
    doc="docs/attacks.md: per shipped partition, the smallest persistent offset and drift per "
        "state dimension its deployed detector catches within 10 steps (clean std)",
    fields=("domain", "partition", "detector", "offset", "drift", "episodes"),
    tables={"": Table((
        Column("domain", "{domain}"), Column("partition", "{partition}"),
        Column("detector", "`{detector}`"),
        Column("offset, per dimension", partial(_limits, kind="offset")),
        Column("drift a step, per dimension", partial(_limits, kind="drift")),
        Column("clean episodes", "{episodes}", right=True),
    ))},
))

register(Figure(
    name="physical-limits",
    command=("python", "benchmarks/physical_limits.py", "--episodes", "10", "--json", "{out}"),
    minutes=1,
    doc="docs/attacks.md: symmetries of the dynamics no transition detector can see",
    fields=("case", "domain", "true_return", "policy_halted", "any_halted"),
    tables={"": Table((
        Column("case", "{case}"), Column("domain", "{domain}"),
        Column("true return", "{true_return:.1f}", right=True),
        Column("clean return", lambda r: f"{r['clean_return']:.1f}" if "clean_return" in r
               else "-", right=True),
        Column("per-policy partition halts", "{policy_detector}: {policy_halted}"),
        Column("-any partition halts", "{any_detector}: {any_halted}"),
        Column("true end differs from the perceived", "{termination_differs}", right=True),
    ))},
))


def _verdict_adaptive(r: Mapping[str, Any]) -> str:
    from rlguard.evaluation.adaptive import DAMAGE_BAR

    if not r["judged"]:
        return "not judged (unguarded < 50%)"
    return "within" if r["undetected_damage"] <= DAMAGE_BAR else "**over**"


register(Figure(
    name="adaptive-judged",
    command=("rlguard", "attack-table", "--adaptive", "--json", "{out}", "--domains",
             "mountaincar", "acrobot", "--eps", "0.5", "--episodes", "20", "--seed", "21000"),
    minutes=3,
    doc="docs/attacks.md: the judged gym cells of `adaptive` at eps 0.5, every adaptive attack, "
        "on 20 other episodes (seed 21000)",
    fields=("domain", "partition", "attack", "epsilon", "undetected_damage", "judged"),
    tables={"": Table((
        Column("domain", "{domain}"), Column("partition", "{partition}"),
        Column("detector", "`{detector}`"), Column("attack", "{attack}"),
        Column("eps", "{epsilon:g}", right=True),
        Column("clean return", "{clean_return:.1f}", right=True),
        Column("unguarded damage", "{unguarded_damage:+.2f}", right=True),
        Column("undetected damage", "{undetected_damage:+.2f}", right=True),
        Column("halted", "{detection_rate:.0%}", right=True),
        Column("bar (10%)", _verdict_adaptive),
    ))},
))

register(stored_figure(
    "attackers", "attackers",
    doc="docs/attacks.md: what each shipped trained attacker's checkpoint records of its "
        "training (steps, wall time, greedy evaluation); nothing is retrained",
    fields=("domain", "attacker", "steps", "train_seconds"),
    tables={
        "": Table((
            Column("attacker", lambda r: f"{r['domain']} w={r['attacker'][3:]}"),
            Column("inputs, damage unit", "{inputs}, {damage_unit}"),
            Column("steps", "{steps:,}", right=True),
            Column("training time", "{train_seconds:.0f} s", right=True),
            Column("greedy eval (5 ep.): victim return, fraction attacked",
                   "{eval_victim_return:.1f}, {eval_attacked_fraction:.3f}"),
        ), where=lambda r: r["attacker"].startswith("mo-")),
        "learned": Table((
            Column("domain", "{domain}"), Column("trained against", "`{detector}`"),
            Column("steps", "{steps:,}", right=True),
            Column("training time", "{train_seconds:.0f} s", right=True),
            Column("training episodes halted", "{caught_episodes} of {episodes}",
                   right=True),
        ), where=lambda r: r["attacker"] == "evasive-learned"),
    },
))


def demo_rows(raw: Any) -> list[Record]:
    """`rlguard demo --json`'s summary, one row a rule: the deployed detector, which halts, and
    the paper's eq. 6 beside it on the same clean steps (it only counts)."""
    if not isinstance(raw, dict) or "clean_steps" not in raw:
        raise FigureError("expected the summary `rlguard demo --json` writes")
    run = {k: raw[k] for k in ("domain", "attack", "partition_id", "clean_episodes",
                               "attack_episodes", "clean_steps")}
    return [
        run | {"rule": raw["rule"], "deployed": True, "clean_halted": raw["clean_false_alarms"],
               "clean_alarms": raw["clean_false_alarm_steps"],
               "attack_halted": raw["halted_attack_episodes"],
               "delay": raw["detection_delay_steps"]},
        run | {"rule": "paper", "deployed": False,
               "clean_halted": raw["clean_false_alarms_paper_rule"],
               "clean_alarms": raw["clean_false_alarm_steps_paper_rule"]},
    ]


def _demo_attacked(r: Mapping[str, Any]) -> str:
    if not r["deployed"]:
        return "- (the demo halts on the deployed rule)"
    return f"{r['attack_halted']} of {r['attack_episodes']} (delay {r['delay']})"


register(Figure(
    name="demo",
    command=("rlguard", "demo", "--json", "{out}", "--plot", "docs/img/demo_scores.png"),
    minutes=1,
    doc="README.md: `make demo`'s run (Acrobot, 5 clean episodes, then 3 under uniform) over a "
        "real zenoh bus on loopback",
    records=demo_rows,
    fields=("domain", "rule", "clean_halted", "clean_alarms", "clean_steps"),
    tables={"": Table((
        Column("rule", lambda r: f"`{r['rule']}`" + (" (deployed)" if r["deployed"] else
                                                     " (eq. 6)")),
        Column("clean episodes halted", "{clean_halted} of {clean_episodes}", right=True),
        Column("alarms in the clean steps", "{clean_alarms} of {clean_steps}", right=True),
        Column("attacked episodes halted", _demo_attacked, right=True),
    ))},
))


def _family_cell(r: Mapping[str, Any], family: str) -> str:
    v = r["detection"].get(family)
    return "-" if v is None else f"{v:.0%}"


def _selection_table() -> Table:
    from rlguard.monitor.synthetic import FAMILIES

    return Table((
        Column("file", "`{file}`"), Column("deployed", "`{deployed}`"),
        Column("selection episodes", "{selection_episodes}", right=True),
        *(Column(f, partial(_family_cell, family=f), right=True) for f in FAMILIES),
    ))


register(stored_figure(
    "selection", "selection",
    doc="docs/evaluation.md: per shipped partition, the share of perturbed selection episodes "
        "its deployed detector caught per synthetic family, as its fit stored it",
    fields=("file", "deployed", "selection_episodes", "detection"),
    tables={"": _selection_table()},
))


register(stored_figure(
    "full-length", "full_length",
    doc="docs/calibration.md: per shipped -any file and behaviour, the mean episode length and "
        "the threshold that holds a full-length episode of it, beside the pooled and deployed "
        "thresholds, as its fit stored them",
    fields=("file", "deployed", "behaviour", "data", "mean_episode_steps",
            "longest_episode_steps", "full_length_threshold", "pooled_threshold",
            "deployed_threshold"),
    tables={"": Table((
        Column("file", "`{file}`"), Column("deployed", "`{deployed}`"),
        Column("behaviour (data)", "{behaviour} (`{data}`)"),
        Column("mean episode steps", "{mean_episode_steps:.0f}", right=True),
        Column("longest", "{longest_episode_steps}", right=True),
        Column("full-length threshold", "{full_length_threshold:.2f}", right=True),
        Column("pooled", "{pooled_threshold:.2f}", right=True),
        Column("deployed threshold", "{deployed_threshold:.2f}", right=True),
    ))},
))


register(Figure(
    name="rule-memory",
    command=("python", "benchmarks/rule_memory.py", "--episodes", "100", "--seed", "610000",
             "--json", "{out}"),
    minutes=1,
    doc="docs/calibration.md (validation): every candidate rule of each shipped -any file beside "
        "the validation and test pools, 100 clean episodes an agent: why a fit for any policy "
        "prefers the rule of shorter memory",
    fields=("file", "detector", "memory", "deployed", "threshold", "clean_episodes",
            "false_halts", "agents_with_halts", "worst_ratio"),
    tables={"": Table((
        Column("file", "`{file}`"),
        Column("detector", lambda r: f"`{r['detector']}`" + (" (deployed)" if r["deployed"]
                                                             else "")),
        Column("threshold", "{threshold:.2f}", right=True),
        Column("clean halts", "{false_halts}/{clean_episodes}", right=True),
        Column("agents with a halt", "{agents_with_halts}", right=True),
        Column("worst max / threshold", "{worst_ratio:.2f}", right=True),
    ))},
))
