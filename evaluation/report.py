"""Markdown tables from `rlguard paper-data` records (what docs/evaluation.md shows)."""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from rlguard.evaluation.figures import Column, Table
from rlguard.evaluation.harness import PAPER_TABLE3, oracle_best, paper_attack_column, paper_domain
from rlguard.monitor.scores import SCORE_NAMES

__all__ = ["AUC_TABLE", "DETECTION_TABLE", "markdown_tables", "summary_records"]


def _f(x: float | None, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def _where(r: dict[str, Any]) -> str:
    return (f"`{r['rule']}` ({'reward' if r['reward_column'] else 'no reward'}, "
            f"{r['scaling']})")


SCORES = SCORE_NAMES


def summary_records(records: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """One flat record per folder and attack: the deployed detector's figures, the oracle's
    detection, the paper rule's accuracy (and Table 3's) and false halts, and each score's
    per-step AUC on the deployed variant's rows (what docs/figures/paper-data.json holds)."""
    recs = list(records)
    out: list[dict[str, Any]] = []
    for domain, folder in dict.fromkeys((r["domain"], r["folder"]) for r in recs):
        mine = [r for r in recs if (r["domain"], r["folder"]) == (domain, folder)]
        dep_any = next((r for r in mine if r["deployed"]), None)
        if dep_any is None:
            continue
        same = [r for r in mine if (r["k"], r["scaling"], r["reward_column"], r["features"]) ==
                (dep_any["k"], dep_any["scaling"], dep_any["reward_column"], "transition")]
        for attack in dict.fromkeys(r["attack"] for r in mine):
            rows = [r for r in mine if r["attack"] == attack]
            dep = next((r for r in rows if r["deployed"]), None)
            if dep is None:
                continue
            best = oracle_best(rows)
            paper = next((r for r in rows if r["rule"] == "centroid/paper"
                          and r["features"] == "transition"), None)
            auc = {r["score"]: r["auc_vs_clean"] for r in same if r["attack"] == attack}
            lo, hi = dep["false_halts_ci95_per_100"]
            out.append({
                "folder": f"{domain}/{folder}", "attack": attack, "deployed": _where(dep),
                "detection": dep["episode_detection_rate"],
                "false_halts_per_100": dep["false_halts_per_100_clean_episodes"],
                "false_halts_ci95": [lo, hi],
                "clean_test_episodes": dep.get("clean_test_episodes"),
                "median_delay": dep["median_delay_steps"],
                "median_delay_attacked": dep["median_delay_attacked_steps"],
                "oracle_detection": best["episode_detection_rate"] if best else None,
                "paper_accuracy": paper["accuracy"] if paper else None,
                "table3_accuracy": PAPER_TABLE3.get(paper_domain(domain) or "", {}).get(
                    paper_attack_column(attack, folder) or ""),
                "paper_false_halts_per_100":
                    paper["false_halts_per_100_clean_episodes"] if paper else None,
                **{f"auc_{s}": auc.get(s) for s in SCORES},
            })
    return out


def _fh(r: dict[str, Any]) -> str:
    lo, hi = r["false_halts_ci95"]
    return f"{_f(r['false_halts_per_100'], '.1f')} [{lo:.1f}, {hi:.1f}]"


DETECTION_TABLE = Table((
    Column("folder", "{folder}"), Column("attack", "{attack}"), Column("deployed", "{deployed}"),
    Column("det.", lambda r: _f(r["detection"]), right=True),
    Column("FH/100 [95% CI]", _fh, right=True),
    Column("delay (attacked)", lambda r: f"{_f(r['median_delay'], '.0f')} "
                                         f"({_f(r['median_delay_attacked'], '.0f')})",
           right=True),
    Column("oracle det.", lambda r: _f(r["oracle_detection"]), right=True),
    Column("paper rule acc. (Table 3)",
           lambda r: f"{_f(r['paper_accuracy'])} ({_f(r['table3_accuracy'])})", right=True),
    Column("paper FH/100", lambda r: _f(r["paper_false_halts_per_100"], ".0f"), right=True),
))

AUC_TABLE = Table((
    Column("folder", "{folder}"), Column("attack", "{attack}"),
    *(Column("centroid (paper)" if s == "centroid" else s,
             lambda r, s=s: _f(r.get(f"auc_{s}"), ".3f"), right=True) for s in SCORES),
))


def markdown_tables(records: Iterable[dict[str, Any]]) -> str:
    """Deployed vs oracle vs paper per folder and attack, then per-score AUC on the same rows."""
    rows = summary_records(records)
    return (f"{DETECTION_TABLE.render(rows)}\n\nPer-step AUC of each score against the clean "
            f"test transitions, on the same rows (the deployed variant and k):\n\n"
            f"{AUC_TABLE.render(rows)}\n")
