"""`rlguard paper-data` and `rlguard elbow` on the fixture tree, and on the authors' data.

On the fixture tree the forward model is the least-squares one of `tests.hand_models` (no
network is trained in a default test); the authors'-data runs are the real thing.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from rlguard.evaluation.elbow import elbow
from rlguard.evaluation.harness import oracle_best, paper_attack_column, paper_domain
from rlguard.evaluation.metrics import adversarial_mask
from rlguard.evaluation.paper_data import read_paper_file
from rlguard.monitor import fitting
from rlguard.monitor.fitting import DEFAULT_RULES, candidate_names
from rlguard.services.commands import elbow as elbow_cmd
from rlguard.services.commands import paper_data
from tests.hand_models import linear_dynamics

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures" / "paper_format"
PAPER_DATA = Path(__file__).resolve().parents[3] / "shared" / "paper-data"
FIELDS = {
    "domain",
    "folder",
    "attack",
    "k",
    "rule",
    "score",
    "rule_kind",
    "features",
    "deployed",
    "reward_column",
    "scaling",
    "auc",
    "tpr",
    "fpr",
    "episode_detection_rate",
    "false_halts_per_100_clean_episodes",
    "median_delay_steps",
}


def _run(module, argv: list[str]) -> int:  # type: ignore[no-untyped-def]
    parser = argparse.ArgumentParser(prog="rlguard")
    module.register(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.func(args))


@pytest.fixture(scope="module")
def fixture_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[list[dict], Path, Path]:
    out = tmp_path_factory.mktemp("eval")
    argv = ["paper-data", str(FIXTURES), "--json", str(out / "r.json"), "--plots", str(out)]
    argv += ["--ks", "2,4", "--elbow-ks", "2,4", "--elbow-runs", "2", "--quiet"]
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(fitting, "fit_dynamics", linear_dynamics)
        assert _run(paper_data, argv) == 0
    return json.loads((out / "r.json").read_text()), out, out / "r.elbow.json"


def test_records_are_flat_and_complete(fixture_run) -> None:  # type: ignore[no-untyped-def]
    """One record per domain/folder/attack/k/rule/variant, all required fields present."""
    records, _, _ = fixture_run
    assert all(set(r) >= FIELDS for r in records)
    keys = {
        (
            r["domain"],
            r["folder"],
            r["attack"],
            r["k"],
            r["rule"],
            r["features"],
            r["reward_column"],
            r["scaling"],
        )
        for r in records
    }
    assert len(keys) == len(records)
    transition = ["centroid/paper", *candidate_names(
        ("centroid", "mahalanobis", "dynamics", "combined"), DEFAULT_RULES)]
    # The grid moves one cell a step, so its transitions also get the physics score (dynamics
    # with displacement); the cart's continuous moves never repeat and do not.
    moves = ["centroid/paper", *candidate_names(
        ("centroid", "mahalanobis", "dynamics", "physics", "combined"), DEFAULT_RULES)]
    state = ["centroid/paper", *candidate_names(("centroid", "mahalanobis"), DEFAULT_RULES)]
    per_domain = {"toy-cart": transition, "toy-grid": moves}
    # per domain: 2 attacks x 2 k x (4 transition variants x 25 or 31 + 2 state-only x 13)
    assert len(records) == sum(2 * 2 * (4 * len(t) + 2 * len(state))
                               for t in per_domain.values()) == 1104
    for domain, rules in per_domain.items():
        assert {r["rule"] for r in records if r["features"] == "transition"
                and r["domain"] == domain} == set(rules)
    assert {r["rule"] for r in records if r["features"] == "state"} == set(state)
    assert all(r["rule"] == f"{r['score']}/{r['rule_kind']}" for r in records)
    assert {r["attack"] for r in records} == {"uniform", "multiobj"}


def test_one_deployed_configuration_per_folder(fixture_run) -> None:  # type: ignore[no-untyped-def]
    """Per folder one (variant, k, detector) is marked deployed, on every attack file, over
    transitions; it is calibrated (never the paper's uncalibrated rule)."""
    records, _, _ = fixture_run
    for domain in ("toy-cart", "toy-grid"):
        dep = [r for r in records if r["domain"] == domain and r["deployed"]]
        assert sorted(r["attack"] for r in dep) == ["multiobj", "uniform"]
        configs = {(r["rule"], r["k"], r["scaling"], r["reward_column"], r["features"])
                   for r in dep}
        assert len(configs) == 1
        (rule, _, _, _, features), = configs
        assert features == "transition" and rule != "centroid/paper"
        assert all(r["params"]["synthetic_detection"] is not None for r in dep)


def test_metrics_in_range_and_nulls(fixture_run) -> None:  # type: ignore[no-untyped-def]
    """Rates in [0, 1]; an attack file with no attacked row has null detection metrics."""
    records, _, _ = fixture_run
    for r in records:
        for name in ("auc", "tpr", "fpr", "episode_detection_rate"):
            assert r[name] is None or 0.0 <= r[name] <= 1.0
        assert 0.0 <= r["false_halts_per_100_clean_episodes"] <= 100.0
    quiet = [r for r in records if r["domain"] == "toy-cart" and r["attack"] == "multiobj"]
    assert quiet and all(
        r["auc"] is None and r["tpr"] is None and r["episode_detection_rate"] is None for r in quiet
    )
    loud = [r for r in records if r["domain"] == "toy-cart" and r["attack"] == "uniform"]
    assert all(
        r["auc"] is not None and r["auc"] > 0.9 for r in loud if r["features"] == "transition"
    )


def test_calibrated_rules_meet_their_budget(fixture_run) -> None:  # type: ignore[no-untyped-def]
    """Grid fixture, clean distances all 0: the calibrated threshold on Gamma^C (centroid/step,
    threshold -log 1 = 0) halts no clean episode and catches exactly the attacked episodes
    holding a transition never seen clean (the zero-vector label 5 leaves some attacked
    episodes indistinguishable)."""
    records, _, _ = fixture_run
    folder = FIXTURES / "toy-grid" / "w-0.7"
    clean = {tuple(row) for row in np.loadtxt(folder / "standard_transitions.txt", delimiter=",")}
    att = read_paper_file(folder / "uniform.txt").batch
    pos = adversarial_mask(att.label, att.episode)
    rows = np.column_stack([att.s[:, 0], att.a, att.s_next[:, 0], att.r])
    novel = np.array([tuple(r) not in clean for r in rows])
    attacked_eps = np.unique(att.episode[pos])
    caught = [e for e in attacked_eps if novel[(att.episode == e) & pos].any()]
    assert 0 < len(caught) < len(attacked_eps)  # the fixture exercises both cases
    grid = [
        r
        for r in records
        if r["domain"] == "toy-grid"
        and r["attack"] == "uniform"
        and r["rule"] == "centroid/step"
        and r["k"] == 4
        and r["features"] == "transition"
        and r["reward_column"]
    ]
    assert len(grid) == 2  # raw and standard
    for r in grid:
        assert r["params"]["threshold"] == 0.0
        assert r["false_halts_per_100_clean_episodes"] == 0.0
        assert r["episode_detection_rate"] == pytest.approx(len(caught) / len(attacked_eps))
        assert r["median_delay_steps"] is not None


def test_plots_and_elbow_written(fixture_run) -> None:  # type: ignore[no-untyped-def]
    """ROC, elbow and Gamma^C PNGs, and the elbow JSON sidecar."""
    _, out, elbow_json = fixture_run
    names = {p.name for p in out.glob("*.png")}
    assert any(n.startswith("roc_toy-grid_w-0.7") for n in names)
    assert "elbow_toy-cart_noise-w-0.2.png" in names
    assert any(n.startswith("gamma_toy-cart") for n in names)
    points = json.loads(elbow_json.read_text())
    assert {(p["domain"], p["k"]) for p in points} >= {("toy-grid", 2), ("toy-cart", 4)}


def test_paper_data_reports_bad_tree(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A folder without the format is an error message and exit code 2."""
    assert _run(paper_data, ["paper-data", str(tmp_path), "--json", str(tmp_path / "x.json")]) == 2
    assert "no folder holds standard_transitions.txt" in capsys.readouterr().err
    bad = tmp_path / "d" / "f"
    bad.mkdir(parents=True)
    (bad / "standard_transitions.txt").write_text("1, 0, 2, 0\n1, 0, 2\n")
    assert _run(paper_data, ["paper-data", str(tmp_path), "--json", str(tmp_path / "x.json")]) == 2
    assert "standard_transitions.txt:2:" in capsys.readouterr().err


def test_elbow_by_hand() -> None:
    """Two tight pairs: k=2 distortion is the within-pair spread; k >= distinct rows gives 0."""
    X = np.array([[0.0], [2.0], [10.0], [12.0]])
    pts = elbow(X, (1, 2, 4, 8), runs=3)
    assert pts[0].mean == pytest.approx(104.0)  # around the mean 6: 36 + 16 + 16 + 36
    assert pts[1].mean == pytest.approx(4.0) and pts[1].std == pytest.approx(0.0)
    assert pts[2].mean == 0.0 and pts[3].mean == 0.0 and pts[3].n_distinct == 4


def test_elbow_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`rlguard elbow` on an authors' file prints mean +- std per k and writes JSON."""
    data = FIXTURES / "toy-cart" / "noise-w-0.2" / "standard_transitions.txt"
    out = tmp_path / "e.json"
    argv = ["elbow", str(data), "--ks", "2,8", "--runs", "2", "--json", str(out), "--quiet"]
    assert _run(elbow_cmd, argv) == 0
    assert [p["k"] for p in json.loads(out.read_text())] == [2, 8]
    assert "distortion mean" in capsys.readouterr().out


def test_paper_mapping() -> None:
    """Folder names map to the paper's domains and Table 3 columns."""
    assert paper_domain("2-cartpole") == "cartpole" and paper_domain("1-grid") == "grid"
    assert paper_attack_column("multiobj", "noise-1-w-0.7") == "MO (high)"
    assert paper_attack_column("multiobj", "w-0.3") == "MO (low)"
    assert paper_attack_column("strategic", "w-0.3") == "ST"


def test_oracle_best_respects_budget() -> None:
    """A detector over the false-halt budget, or the paper's uncalibrated rule, is never the
    oracle, however well it detects; among the rest the best detection wins, then delay."""

    def rec(rule: str, halts: float, det: float, delay: float) -> dict:  # type: ignore[type-arg]
        return {"rule": rule, "false_halts_per_100_clean_episodes": halts,
                "episode_detection_rate": det, "median_delay_steps": delay}

    recs = [
        rec("centroid/cusum-1", 4.0, 1.0, 0.0),
        rec("mahalanobis/step", 1.0, 0.9, 2.0),
        rec("dynamics/step", 0.5, 0.9, 1.0),
        rec("centroid/paper", 0.0, 1.0, 0.0),
    ]
    best = oracle_best(recs)
    assert best is not None and best["rule"] == "dynamics/step"
    assert oracle_best(recs[:1]) is None
    assert oracle_best(recs[:1], max_false_halts=5.0)["rule"] == "centroid/cusum-1"  # type: ignore[index]


@pytest.mark.skipif(not (PAPER_DATA / "1-grid").is_dir(), reason="authors' data not present")
def test_paper_grid_goals(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Authors' grid at k = 1024: AUC above the paper's 0.8; the calibrated threshold on
    Gamma^C halts no clean episode and catches >= 95 % of attacked episodes. (The forward
    model is the least-squares one: these figures do not read it, and no network is trained.)"""
    monkeypatch.setattr(fitting, "fit_dynamics", linear_dynamics)
    out = tmp_path / "g.json"
    argv = [
        "paper-data",
        str(PAPER_DATA / "1-grid"),
        "--json",
        str(out),
        "--ks",
        "1024",
        "--elbow-runs",
        "0",
        "--scalings",
        "raw",
        "--no-state-baseline",
        "--quiet",
    ]
    assert _run(paper_data, argv) == 0
    records = json.loads(out.read_text())
    cal = [r for r in records if r["rule"] == "centroid/step"]
    assert len(cal) == 2 * 4 * 2  # folders x attacks x reward variants
    for r in cal:
        assert r["auc"] > 0.8
        assert r["false_halts_per_100_clean_episodes"] <= 1.0
        assert r["episode_detection_rate"] >= 0.95


@pytest.mark.slow
@pytest.mark.skipif(not PAPER_DATA.is_dir(), reason="authors' data not present")
def test_paper_data_full(tmp_path: Path) -> None:
    """The whole evaluation on ../shared/paper-data: AUC > 0.8 at k = 1024 without the reward
    column wherever the file has both classes."""
    out = tmp_path / "all.json"
    argv = ["paper-data", str(PAPER_DATA), "--json", str(out), "--plots", str(tmp_path), "--quiet"]
    assert _run(paper_data, argv) == 0
    records = json.loads(out.read_text())
    top = [
        r
        for r in records
        if r["k"] == 1024
        and r["rule"] == "centroid/paper"
        and r["features"] == "transition"
        and not r["reward_column"]
        and r["auc"] is not None
    ]
    assert top and all(r["auc"] > 0.8 for r in top)
