"""Markdown tables from `rlguard paper-data` records (what docs/evaluation.md shows)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from evaluation.harness import PAPER_TABLE3, oracle_best, paper_attack_column, paper_domain

__all__ = ["markdown_tables"]


def _f(x: float | None, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def _where(r: dict[str, Any]) -> str:
    return (f"`{r['rule']}` ({'reward' if r['reward_column'] else 'no reward'}, "
            f"{r['scaling']})")


def markdown_tables(records: Iterable[dict[str, Any]]) -> str:
    """Deployed vs oracle vs paper per folder and attack, then per-score AUC on the same rows."""
    recs = list(records)
    folders = list(dict.fromkeys((r["domain"], r["folder"]) for r in recs))
    out = ["| folder | attack | deployed | det. | FH/100 [95% CI] | delay (attacked) | "
           "oracle det. | paper rule acc. (Table 3) | paper FH/100 |",
           "| --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for domain, folder in folders:
        mine = [r for r in recs if (r["domain"], r["folder"]) == (domain, folder)]
        for attack in dict.fromkeys(r["attack"] for r in mine):
            rows = [r for r in mine if r["attack"] == attack]
            dep = next((r for r in rows if r["deployed"]), None)
            best = oracle_best(rows)
            paper = next((r for r in rows if r["rule"] == "centroid/paper"
                          and r["features"] == "transition"), None)
            t3 = PAPER_TABLE3.get(paper_domain(domain) or "", {}).get(
                paper_attack_column(attack, folder) or "")
            if dep is None:
                continue
            lo, hi = dep["false_halts_ci95_per_100"]
            out.append(
                f"| {domain}/{folder} | {attack} | {_where(dep)} | "
                f"{_f(dep['episode_detection_rate'])} | "
                f"{_f(dep['false_halts_per_100_clean_episodes'], '.1f')} [{lo:.1f}, {hi:.1f}] | "
                f"{_f(dep['median_delay_steps'], '.0f')} "
                f"({_f(dep['median_delay_attacked_steps'], '.0f')}) | "
                f"{_f(best['episode_detection_rate'] if best else None)} | "
                f"{_f(paper['accuracy'] if paper else None)} ({_f(t3)}) | "
                f"{_f(paper['false_halts_per_100_clean_episodes'] if paper else None, '.0f')} |")
    out += ["", "Per-step AUC of each score against the clean test transitions, on the same "
            "rows (the deployed variant and k):", "",
            "| folder | attack | centroid (paper) | mahalanobis | dynamics | combined |",
            "| --- | --- | ---: | ---: | ---: | ---: |"]
    for domain, folder in folders:
        mine = [r for r in recs if (r["domain"], r["folder"]) == (domain, folder)]
        dep = next((r for r in mine if r["deployed"]), None)
        if dep is None:
            continue
        same = [r for r in mine if (r["k"], r["scaling"], r["reward_column"], r["features"]) ==
                (dep["k"], dep["scaling"], dep["reward_column"], "transition")]
        for attack in dict.fromkeys(r["attack"] for r in same):
            by = {r["score"]: r["auc_vs_clean"] for r in same if r["attack"] == attack}
            out.append(f"| {domain}/{folder} | {attack} | " + " | ".join(
                _f(by.get(s), ".3f") for s in ("centroid", "mahalanobis", "dynamics",
                                               "combined")) + " |")
    return "\n".join(out) + "\n"
