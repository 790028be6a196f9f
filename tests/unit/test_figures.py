"""The published tables are the rendering of their committed JSON, and every JSON says where it
came from (evaluation/figures.py, evaluation/figure_registry.py)."""

from __future__ import annotations

import json
import operator
import subprocess
from pathlib import Path

import pytest

from rlguard.evaluation.figure_registry import FIGURES
from rlguard.evaluation.figures import (
    FIGURE_DIR,
    META_KEYS,
    Column,
    Figure,
    FigureError,
    Table,
    documents,
    load,
    make,
    markers,
    render_text,
    stale,
)

REPO = Path(__file__).resolve().parents[2]


def test_every_committed_table_equals_the_rendering_of_its_json() -> None:
    assert stale(FIGURES, REPO) == [], (
        "run `python -m rlguard.evaluation.figures render` and commit")


def test_every_marker_names_a_registered_figure_with_a_json() -> None:
    keys = [k for doc in documents(REPO) if doc.is_file() for k in markers(doc.read_text())]
    for key in keys:
        name = key.partition(":")[0]
        assert name in FIGURES, f"marker figure:{key} names no registered figure"
        assert (REPO / FIGURE_DIR / f"{name}.json").is_file(), f"{name}.json is not committed"


def test_every_committed_json_is_registered_and_carries_its_meta() -> None:
    paths = sorted((REPO / FIGURE_DIR).glob("*.json"))
    for path in paths:
        assert path.stem in FIGURES, f"{path.name}: no registered figure makes it"
        data = load(FIGURES[path.stem], REPO)  # raises on a missing meta key or no records
        assert all(data["meta"][k] not in (None, "") for k in META_KEYS)
        assert data["meta"]["command"] == FIGURES[path.stem].command_line(), (
            f"{path.name} was made by another command than the registered one")


def test_every_registered_figure_has_a_command_and_a_table() -> None:
    for figure in FIGURES.values():
        assert figure.command and figure.tables and "" in figure.tables, figure.name
        assert "{out}" in figure.command, f"{figure.name}: its command writes no JSON"


def test_every_figures_minutes_tells_how_long_its_last_run_took() -> None:
    # `figures list` is what a user plans `make figures` by: an estimate 4-5x too high (as the
    # registry once had) or one a run overshoots twofold is a wrong answer. The band is wide
    # because a shared machine's load moves a run's time two- to threefold.
    for path in sorted((REPO / FIGURE_DIR).glob("*.json")):
        figure = FIGURES[path.stem]
        seconds = json.loads(path.read_text())["meta"].get("seconds")
        if seconds is None:
            continue
        taken = seconds / 60
        assert taken <= 2 * figure.minutes, (
            f"{figure.name}: its last run took {taken:.1f} min, registered {figure.minutes}")
        assert figure.minutes <= 3 * taken + 1, (
            f"{figure.name}: registered {figure.minutes} min, its last run took {taken:.1f}")


# -- the machinery can fail -----------------------------------------------------------------


def _toy(tmp_path: Path) -> tuple[dict[str, Figure], Path]:
    figure = Figure(name="toy", command=("python", "-c", "", "{out}"), minutes=0,
                    tables={"": Table((Column("domain", "{domain}"),
                                       Column("FH/100", "{fh:.1f}", right=True))),
                            "grid": Table((Column("FH/100", "{fh:.1f}"),),
                                          where=lambda r: r["domain"] == "grid")})
    (tmp_path / FIGURE_DIR).mkdir(parents=True)
    data = {"meta": {"commit": "abc", "command": figure.command_line(), "cores": 2,
                     "date": "2026-12-19T00:00:00Z"},
            "records": [{"domain": "grid", "fh": 0.0}, {"domain": "cartpole", "fh": 2.5}]}
    (tmp_path / FIGURE_DIR / "toy.json").write_text(json.dumps(data))
    doc = "# t\n\n<!-- figure:toy -->\n<!-- /figure:toy -->\n\n<!-- figure:toy:grid -->\n" \
          "<!-- /figure:toy:grid -->\n"
    (tmp_path / "README.md").write_text(render_text(doc, {"toy": figure}, tmp_path))
    return {"toy": figure}, tmp_path


def test_a_region_edited_by_hand_or_a_json_changed_is_stale(tmp_path: Path) -> None:
    registry, root = _toy(tmp_path)
    text = (root / "README.md").read_text()
    assert "| cartpole | 2.5 |" in text and "| 0.0 |" in text
    assert "| cartpole |" not in text.split("figure:toy:grid")[1]  # the view's filter
    assert "`python -c '' out/figures/toy.json` at abc, 2 cores, 2026-12-19" in text
    assert stale(registry, root) == []
    (root / "README.md").write_text(text.replace("| cartpole | 2.5 |", "| cartpole | 0.5 |"))
    assert stale(registry, root) == ["README.md"]
    (root / "README.md").write_text(text)
    data = json.loads((root / FIGURE_DIR / "toy.json").read_text())
    data["records"][1]["fh"] = 3.0
    (root / FIGURE_DIR / "toy.json").write_text(json.dumps(data))
    assert stale(registry, root) == ["README.md"]


@pytest.mark.parametrize("broken", ["no-meta", "no-commit", "no-records"])
def test_a_json_without_its_meta_or_records_is_refused(tmp_path: Path, broken: str) -> None:
    registry, root = _toy(tmp_path)
    data = json.loads((root / FIGURE_DIR / "toy.json").read_text())
    if broken == "no-meta":
        del data["meta"]
    elif broken == "no-commit":
        del data["meta"]["commit"]
    else:
        data["records"] = []
    (root / FIGURE_DIR / "toy.json").write_text(json.dumps(data))
    with pytest.raises(FigureError, match=r"meta|records"):
        stale(registry, root)


def test_unbalanced_or_unknown_markers_are_errors(tmp_path: Path) -> None:
    registry, root = _toy(tmp_path)
    with pytest.raises(FigureError, match="unbalanced"):
        render_text("<!-- figure:toy -->\nno end\n", registry, root)
    with pytest.raises(FigureError, match="no figure 'nope'"):
        render_text("<!-- figure:nope -->\n<!-- /figure:nope -->\n", registry, root)
    with pytest.raises(FigureError, match="no view 'x'"):
        render_text("<!-- figure:toy:x -->\n<!-- /figure:toy:x -->\n", registry, root)


def test_make_runs_the_command_and_stamps_the_commit(tmp_path: Path) -> None:
    script = ("import json, sys; json.dump({'records': [{'domain': 'grid', 'fh': 1.25}]}, "
              "open(sys.argv[1], 'w'))")
    figure = Figure(name="made", command=("python", "-c", script, "{out}"), minutes=0,
                    tables={"": Table((Column("FH/100", "{fh}"),))}, fields=("fh",))
    for cmd in (["init", "-q"], ["-c", "user.name=t", "-c", "user.email=t@t", "commit", "-q",
                                 "--allow-empty", "-m", "x"]):
        subprocess.run(["git", *cmd], cwd=tmp_path, check=True)
    head = subprocess.run(["git", "rev-parse", "--short=12", "HEAD"], cwd=tmp_path, check=True,
                          capture_output=True, text=True).stdout.strip()
    data = json.loads(make(figure, tmp_path).read_text())
    assert data["records"] == [{"domain": "grid", "fh": 1.25}]
    assert data["meta"]["commit"] == head and data["meta"]["dirty"] is False
    assert data["meta"]["command"] == figure.command_line()
    failing = Figure(name="bad", command=("python", "-c", "import sys; sys.exit(3)", "{out}"),
                     minutes=0, tables=figure.tables)
    with pytest.raises(FigureError, match="exited 3"):
        make(failing, tmp_path)


def test_only_a_change_outside_the_figures_outputs_marks_a_figure_dirty(tmp_path: Path) -> None:
    """In a `make figures` run each figure finds the plots and JSON of the ones before it
    changed: that is not a hand-made change; a changed source file is, and the state is the
    tree's before the command runs (what the command itself writes does not count)."""
    writes_code = ("import json, sys, pathlib; pathlib.Path('code.py').write_text('x = 3'); "
                   "json.dump({'records': [{'fh': 1}]}, open(sys.argv[1], 'w'))")
    figure = Figure(name="made", command=("python", "-c", writes_code, "{out}"), minutes=0,
                    tables={"": Table((Column("FH", "{fh}"),))}, fields=("fh",))
    for d in ("docs/img", "docs/figures"):
        (tmp_path / d).mkdir(parents=True)
    (tmp_path / "docs" / "img" / "plot.png").write_text("old")
    (tmp_path / "docs" / "figures" / "other.json").write_text("{}")
    (tmp_path / "code.py").write_text("x = 1\n")
    for cmd in (["init", "-q"], ["add", "."], ["-c", "user.name=t", "-c", "user.email=t@t",
                                             "commit", "-q", "-m", "x"]):
        subprocess.run(["git", *cmd], cwd=tmp_path, check=True)
    (tmp_path / "docs" / "img" / "plot.png").write_text("new")
    (tmp_path / "docs" / "figures" / "other.json").write_text('{"changed": 1}')
    assert json.loads(make(figure, tmp_path).read_text())["meta"]["dirty"] is False
    assert (tmp_path / "code.py").read_text() == "x = 3"  # the command did change a source
    assert json.loads(make(figure, tmp_path).read_text())["meta"]["dirty"] is True


# -- the benchmark's verdicts -----------------------------------------------------------------


def test_the_benchmark_judges_every_shipped_partitions_deployed_step_and_marks_it() -> None:
    path = REPO / FIGURE_DIR / "bench.json"
    if not path.is_file():
        pytest.skip("docs/figures/bench.json not made yet")
    records = json.loads(path.read_text())["records"]
    judged = {r["name"]: r for r in records if "target" in r}
    shipped = sorted(p.stem for p in (REPO / "monitor" / "partitions").glob("*.npz"))
    assert sorted(n.removeprefix("deployed_step_us_") for n in judged
                  if n.startswith("deployed_step_us_") and "/" not in n) == shipped
    ops = {"<=": operator.le, ">=": operator.ge}
    for name, r in judged.items():
        op, target = r["target"].split()
        assert r["met"] == ops[op](r["value"], float(target)), name
    for r in records:  # a figure of several rounds: its median lies within its spread
        if "min" in r:
            assert r["min"] <= r["value"] <= r["max"] and r["runs"] >= 2, r["name"]


def test_the_bench_table_shows_the_median_and_the_spread_of_the_rounds() -> None:
    table = FIGURES["bench"].tables[""]
    rounds = {"name": "x/y", "value": 0.61, "unit": "ratio", "min": 0.55, "max": 0.7,
              "runs": 3, "target": ">= 0.6", "met": True}
    once = {"name": "lost", "value": 0.0, "unit": "transitions", "target": "<= 0",
            "met": True}
    lines = table.render([rounds, once]).splitlines()
    assert lines[0] == "| record | median | spread | target | verdict |"
    assert lines[2] == "| `x/y` | 0.610 | 0.550 - 0.700 | >= 0.6 | met |"
    assert lines[3] == "| `lost` | 0 transitions |  | <= 0 | met |"


def test_figures_of_the_shipped_partitions_were_made_with_the_shipped_files() -> None:
    """A refit of `monitor/partitions/` without `make figures` leaves the published
    transfer figures describing other files: their records name the partition ids."""
    from rlguard.monitor.partition import Partition

    shipped: dict[str, str] = {}
    for path in sorted((REPO / FIGURE_DIR).glob("*.json")):
        for r in json.loads(path.read_text())["records"]:
            if "partition_id" not in r or "partition" not in r:
                continue
            file = REPO / "monitor" / "partitions" / r["partition"]
            if r["partition"] not in shipped:
                shipped[r["partition"]] = Partition.load(file).partition_id
            assert r["partition_id"] == shipped[r["partition"]], (
                f"{path.name} was made with another {r['partition']}: "
                f"python -m rlguard.evaluation.figures make {path.stem}")


def test_the_adaptive_table_reads_across_budgets_and_marks_judged_cells_over_the_bar() -> None:
    """One row a (domain, partition, attack), its cells by eps; bold only where the unguarded
    damage is judged (>= 50%) and the undetected damage exceeds 10%; a missing eps is '-'."""
    from rlguard.evaluation.figure_registry import adaptive_rows

    def cell(eps: float, unguarded: float, undetected: float) -> dict[str, object]:
        return {"domain": "grid", "partition": "grid-any.npz", "detector": "dynamics/step",
                "attack": "evasive-greedy", "clean_return": 10.0, "episodes": 10, "kappa": 0.9,
                "epsilon": eps, "unguarded_damage": unguarded, "undetected_damage": undetected,
                "detection_rate": 0.0, "judged": unguarded >= 0.5}

    raw = {"records": [cell(0.5, 1.0, 1.0), cell(0.2, 0.0, 0.0), cell(0.1, 0.4, 0.3)],
           "judged": {}}
    rows = adaptive_rows(raw)
    assert len(rows) == 1 and [c["epsilon"] for c in rows[0]["cells"]] == [0.1, 0.2, 0.5]
    text = FIGURES["adaptive"].tables[""].render(rows)
    line = text.splitlines()[-1]
    assert "**+1.00 → +1.00 (0%)**" in line  # judged, over the bar
    assert "+0.40 → +0.30 (0%)" in line and "**+0.40" not in line  # over 10%, not judged
    assert line.count(" - |") == 2 or line.count("| - ") == 2  # eps 0.02 and 0.05 absent
