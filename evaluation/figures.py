"""Published figures: one registry, one JSON per figure, one renderer for every table.

Every number README.md and docs/ publish comes from a registered `Figure`: a command that
writes its JSON, and the tables rendered from it. `make figures` runs them all; each result
lands in `docs/figures/<name>.json` as `{"meta": {commit, command, cores, date, ...},
"records": [...]}`. The markdown regions between `<!-- figure:NAME -->` and
`<!-- /figure:NAME -->` (or `figure:NAME:VIEW` for another table of the same figure) are
rewritten from those files by `render`, and `tests/unit/test_figures.py` fails when a
committed region differs from the rendering of its committed JSON.

    python -m rlguard.evaluation.figures list                 # names, commands, minutes
    python -m rlguard.evaluation.figures make NAME [NAME...]  # run (all if none), then render
    python -m rlguard.evaluation.figures render               # rewrite the regions from the JSONs
    python -m rlguard.evaluation.figures check                # exit 1 when a region is stale

The registry itself is `evaluation/figure_registry.py`.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import re
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
FIGURE_DIR = Path("docs/figures")
RAW_DIR = Path("out/figures")  # what a command writes before the records are taken from it
META_KEYS = ("commit", "command", "cores", "date")

Record = dict[str, Any]
Cell = str | Callable[[Mapping[str, Any]], str]


class FigureError(ValueError):
    """A figure that cannot be made, read or rendered; the message names it."""


@dataclass(frozen=True)
class Column:
    """One table column: `cell` is a `str.format` template over a record's fields (or a
    function of the record); `right` aligns numbers."""

    header: str
    cell: Cell
    right: bool = False

    def render(self, record: Mapping[str, Any]) -> str:
        if callable(self.cell):
            return self.cell(record)
        try:
            return self.cell.format_map(record)
        except (KeyError, IndexError, ValueError, TypeError) as exc:
            raise FigureError(f"column {self.header!r}: {exc!r} in record {dict(record)}") from exc


@dataclass(frozen=True)
class Table:
    """A markdown table of a figure's records, in their order; `where` keeps some."""

    columns: tuple[Column, ...]
    where: Callable[[Mapping[str, Any]], bool] | None = None

    def render(self, records: Sequence[Mapping[str, Any]]) -> str:
        rows = [r for r in records if self.where is None or self.where(r)]
        if not rows:
            raise FigureError("the table keeps no record")
        head = "| " + " | ".join(c.header for c in self.columns) + " |"
        rule = "| " + " | ".join("---:" if c.right else "---" for c in self.columns) + " |"
        body = ["| " + " | ".join(c.render(r) for c in self.columns) + " |" for r in rows]
        return "\n".join([head, rule, *body])


def as_records(raw: Any) -> list[Record]:
    """The default reading of a command's JSON: a list of records, or `{"records": [...]}`."""
    records = raw.get("records") if isinstance(raw, dict) else raw
    if not isinstance(records, list) or not all(isinstance(r, dict) for r in records):
        raise FigureError("expected a JSON list of objects or {'records': [...]}")
    return records


@dataclass(frozen=True)
class Figure:
    """A published figure: `command` (argv; `{out}` is the JSON path it must write, a first
    word `rlguard` or `python` runs this tree's) and how its records read from that JSON."""

    name: str
    command: tuple[str, ...]
    tables: Mapping[str, Table]  # "" is the view `<!-- figure:NAME -->` renders
    minutes: float  # about how long `make` takes on 2 shared cores
    records: Callable[[Any], list[Record]] = as_records
    doc: str = ""
    # Fields every record must carry: the check fails on a JSON made before they existed.
    fields: tuple[str, ...] = field(default=())

    def command_line(self) -> str:
        return shlex.join(a.replace("{out}", str(RAW_DIR / f"{self.name}.json"))
                          for a in self.command)


# -- making ------------------------------------------------------------------------------------


def _argv(figure: Figure, out: Path) -> list[str]:
    argv = [a.replace("{out}", str(out)) for a in figure.command]
    if argv[0] == "rlguard":
        return [sys.executable, "-m", "rlguard", *argv[1:]]
    if argv[0] == "python":
        return [sys.executable, *argv[1:]]
    return argv


def _git(root: Path, *args: str) -> str:
    return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True,
                          check=True).stdout.strip()


#: What figures write: a tree changed only there was not changed by hand (a `make figures` run
#: of several figures leaves each one's outputs for the next to see).
OUTPUT_DIRS = (FIGURE_DIR, Path("docs/img"))


def tree_state(root: Path) -> tuple[str, bool]:
    """(commit, dirty): dirty when a tracked file outside the figures' outputs has changed."""
    try:
        commit = _git(root, "rev-parse", "--short=12", "HEAD")
        dirty = bool(_git(root, "status", "--porcelain", "--untracked-files=no", "--", ".",
                          *(f":(exclude){d.as_posix()}" for d in OUTPUT_DIRS)))
    except (OSError, subprocess.CalledProcessError):
        commit, dirty = "unknown", True
    return commit, dirty


def make_meta(figure: Figure, root: Path, seconds: float,
              state: tuple[str, bool] | None = None) -> dict[str, Any]:
    """Where the records come from: the commit (with `dirty` when the tree had changes before
    the run), the command, the cores, the UTC date, how long it ran and the load it ran under."""
    commit, dirty = state if state is not None else tree_state(root)
    return {
        "commit": commit,
        "dirty": dirty,
        "command": figure.command_line(),
        "cores": os.cpu_count() or 0,
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "seconds": round(seconds, 1),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }


def make(figure: Figure, root: Path = REPO) -> Path:
    """Run the figure's command in `root` and write `docs/figures/<name>.json`."""
    out = root / RAW_DIR / f"{figure.name}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.unlink(missing_ok=True)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(root), *filter(None, [os.environ.get("PYTHONPATH")])])}
    state = tree_state(root)  # before the command writes its plots into docs/img
    start = time.monotonic()
    done = subprocess.run(_argv(figure, RAW_DIR / f"{figure.name}.json"), cwd=root, env=env)
    seconds = time.monotonic() - start
    if done.returncode != 0:
        raise FigureError(f"figure {figure.name}: `{figure.command_line()}` exited "
                          f"{done.returncode}")
    if not out.is_file():
        raise FigureError(f"figure {figure.name}: `{figure.command_line()}` wrote no {out}")
    records = figure.records(json.loads(out.read_text()))
    result = {"meta": make_meta(figure, root, seconds, state), "records": records}
    check_records(figure, result)
    path = root / FIGURE_DIR / f"{figure.name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=1) + "\n")
    return path


# -- reading and rendering ---------------------------------------------------------------------


def check_records(figure: Figure, data: Any) -> None:
    if not isinstance(data, dict) or not isinstance(data.get("meta"), dict):
        raise FigureError(f"figure {figure.name}: no meta object")
    missing = [k for k in META_KEYS if data["meta"].get(k) in (None, "")]
    if missing:
        raise FigureError(f"figure {figure.name}: meta lacks {', '.join(missing)}")
    records = data.get("records")
    if not isinstance(records, list) or not records:
        raise FigureError(f"figure {figure.name}: no records")
    for r in records:
        lacking = [f for f in figure.fields if f not in r]
        if lacking:
            raise FigureError(f"figure {figure.name}: a record lacks {', '.join(lacking)}: {r}")


def load(figure: Figure, root: Path = REPO) -> dict[str, Any]:
    path = root / FIGURE_DIR / f"{figure.name}.json"
    if not path.is_file():
        raise FigureError(f"figure {figure.name}: {FIGURE_DIR / path.name} is missing "
                          f"(python -m rlguard.evaluation.figures make {figure.name})")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise FigureError(f"figure {figure.name}: {path.name} is not JSON: {exc}") from exc
    check_records(figure, data)
    return data


def provenance(data: Mapping[str, Any], name: str) -> str:
    meta = data["meta"]
    dirty = " (with uncommitted changes)" if meta.get("dirty") else ""
    load = meta.get("load_average_1min")
    load = "" if load is None else f", load average {load:g}"
    return (f"*`{FIGURE_DIR / name}.json`: `{meta['command']}` at {meta['commit']}{dirty}, "
            f"{meta['cores']} cores{load}, {meta['date'][:10]}.*")


def render_view(registry: Mapping[str, Figure], key: str, root: Path = REPO) -> str:
    name, _, view = key.partition(":")
    if name not in registry:
        raise FigureError(f"marker figure:{key}: no figure {name!r} is registered")
    figure = registry[name]
    if view not in figure.tables:
        raise FigureError(f"marker figure:{key}: figure {name} has no view {view!r}; "
                          f"views: {sorted(figure.tables)}")
    data = load(figure, root)
    try:
        table = figure.tables[view].render(data["records"])
    except FigureError as exc:
        raise FigureError(f"marker figure:{key}: {exc}") from exc
    return f"{table}\n\n{provenance(data, name)}"


# Markers stand on their own lines (a marker quoted inside a sentence is text).
MARKER = re.compile(r"^<!-- figure:(?P<key>[\w.-]+(?::[\w.-]+)?) -->\n(?P<body>.*?)"
                    r"^<!-- /figure:(?P=key) -->$", re.DOTALL | re.MULTILINE)
OPEN = re.compile(r"^<!-- (/?)figure:([\w.:-]+) -->$", re.MULTILINE)


def markers(text: str) -> list[str]:
    """Every region's key, checking that each opening has its closing."""
    opened = [m.group(2) for m in OPEN.finditer(text) if not m.group(1)]
    closed = [m.group(2) for m in OPEN.finditer(text) if m.group(1)]
    regions = [m.group("key") for m in MARKER.finditer(text)]
    if sorted(opened) != sorted(regions) or sorted(closed) != sorted(regions):
        raise FigureError(f"unbalanced figure markers: opened {opened}, closed {closed}")
    return regions


def render_text(text: str, registry: Mapping[str, Figure], root: Path = REPO) -> str:
    markers(text)
    return MARKER.sub(lambda m: f"<!-- figure:{m.group('key')} -->\n"
                                f"{render_view(registry, m.group('key'), root)}\n"
                                f"<!-- /figure:{m.group('key')} -->", text)


def documents(root: Path = REPO) -> list[Path]:
    """The markdown that publishes figures: README.md and everything under docs/."""
    return [root / "README.md", *sorted((root / "docs").rglob("*.md"))]


def stale(registry: Mapping[str, Figure], root: Path = REPO) -> list[str]:
    """Documents whose regions differ from the rendering of the committed JSONs."""
    return [str(p.relative_to(root)) for p in documents(root)
            if p.is_file() and render_text(p.read_text(), registry, root) != p.read_text()]


def render_all(registry: Mapping[str, Figure], root: Path = REPO) -> list[Path]:
    """Rewrite every document's regions; a document that cannot be rendered (a JSON not made
    yet) is left as it is, and named in the error raised once the others are written."""
    changed, failed = [], []
    for path in documents(root):
        if not path.is_file():
            continue
        text = path.read_text()
        try:
            new = render_text(text, registry, root)
        except FigureError as exc:
            failed.append(f"{path.relative_to(root)}: {exc}")
            continue
        if new != text:
            path.write_text(new)
            changed.append(path)
    if failed:
        raise FigureError("not rendered:\n  " + "\n  ".join(failed))
    return changed


# -- CLI ---------------------------------------------------------------------------------------


def _registry() -> dict[str, Figure]:
    from rlguard.evaluation.figure_registry import FIGURES

    return FIGURES


def _names(registry: Mapping[str, Figure], names: Iterable[str]) -> list[Figure]:
    unknown = [n for n in names if n not in registry]
    if unknown:
        raise FigureError(f"unknown figure(s) {', '.join(unknown)}; known: "
                          f"{', '.join(registry)}")
    return [registry[n] for n in names] or list(registry.values())


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m rlguard.evaluation.figures",
                                     description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="action", required=True)
    sub.add_parser("list", help="every registered figure, its command and duration")
    p = sub.add_parser("make", help="run figures' commands (all when none named), then render")
    p.add_argument("names", nargs="*")
    sub.add_parser("render", help="rewrite README/docs regions from docs/figures/*.json")
    sub.add_parser("check", help="exit 1 when a region differs from its JSON's rendering")
    args = parser.parse_args(argv)
    registry = _registry()
    try:
        if args.action == "list":
            for f in registry.values():
                print(f"{f.name:28s} ~{f.minutes:5.1f} min  {f.command_line()}")
            return 0
        if args.action == "make":
            figures = _names(registry, args.names)
            failed = []
            for i, f in enumerate(figures, 1):
                print(f"[{i}/{len(figures)}] {f.name} (~{f.minutes:g} min): {f.command_line()}",
                      flush=True)
                try:
                    print(f"  -> {make(f).relative_to(REPO)}", flush=True)
                except FigureError as exc:
                    print(f"  FAILED: {exc}", file=sys.stderr, flush=True)
                    failed.append(f.name)
            try:
                for path in render_all(registry):
                    print(f"rendered {path.relative_to(REPO)}")
            except FigureError as exc:
                print(f"figures: {exc}", file=sys.stderr)
                failed.append("render")
            if failed:
                print(f"failed: {', '.join(failed)}", file=sys.stderr)
            return 1 if failed else 0
        if args.action == "render":
            for path in render_all(registry):
                print(f"rendered {path.relative_to(REPO)}")
            return 0
        out = stale(registry)
        for path in out:
            print(f"stale: {path} (python -m rlguard.evaluation.figures render)", file=sys.stderr)
        return 1 if out else 0
    except FigureError as exc:
        print(f"figures: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
