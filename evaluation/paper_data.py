"""The authors' published text format (rmajadas/Adversarial-detector, `Transitions/`).

One transition a line, comma-separated: `s..., a, s'..., r` (clean files, 2n+2 fields) or
`s..., a, s'..., r, label` (attack files, 2n+3 fields). The state dimension n follows from the
field count (its parity says whether a label is present). Episodes are not marked: they are
recovered from the chaining of rows (each row's s equals the previous row's s' until an episode
ends). `label` is the index of the perturbation added to that row's s'.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from rlguard.evaluation.errors import PaperDataError
from rlguard.protocol.batch import TransitionBatch

__all__ = [
    "ATTACK_STEMS",
    "CLEAN_FILE",
    "VALIDATION_FILE",
    "PaperFile",
    "PaperFolder",
    "discover_folders",
    "read_paper_file",
    "recover_episodes",
]

CLEAN_FILE = "standard_transitions.txt"
VALIDATION_FILE = "validation.txt"
ATTACK_STEMS = ("uniform", "strategic", "q_attack", "multiobj")


@dataclass(frozen=True)
class PaperFile:
    """One file read: the transitions as a batch (label 0 everywhere for clean files)."""

    path: Path
    state_dim: int
    labelled: bool
    batch: TransitionBatch

    @property
    def n_episodes(self) -> int:
        return self.batch.n_episodes


def _parse_rows(path: Path) -> tuple[NDArray[np.float64], list[int]]:
    """All fields as floats, plus the 1-based line number of each row (blank lines skipped)."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError as exc:
        msg = f"{path}: no such file"
        raise PaperDataError(msg) from exc
    except (OSError, UnicodeDecodeError) as exc:
        msg = f"{path}: cannot read ({exc})"
        raise PaperDataError(msg) from exc
    rows: list[list[float]] = []
    line_numbers: list[int] = []
    width = -1
    for lineno, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.split(",")
        if width < 0:
            width = len(fields)
        elif len(fields) != width:
            first = line_numbers[0]
            msg = f"{path}:{lineno}: {len(fields)} fields, expected {width} like line {first}"
            raise PaperDataError(msg)
        values: list[float] = []
        for col, field in enumerate(fields, start=1):
            try:
                v = float(field)
            except ValueError:
                msg = f"{path}:{lineno}: field {col} ({field.strip()!r}) is not a number"
                raise PaperDataError(msg) from None
            if not math.isfinite(v):
                msg = f"{path}:{lineno}: field {col} ({field.strip()!r}) is not finite"
                raise PaperDataError(msg)
            values.append(v)
        rows.append(values)
        line_numbers.append(lineno)
    if not rows:
        msg = f"{path}: no transitions (empty file)"
        raise PaperDataError(msg)
    return np.asarray(rows, dtype=np.float64), line_numbers


def recover_episodes(s: NDArray[np.float64], s_next: NDArray[np.float64]) -> NDArray[np.int64]:
    """Episode index per row: a new episode starts wherever s differs from the previous s'."""
    if len(s) == 0:
        return np.zeros(0, dtype=np.int64)
    breaks = np.any(s[1:] != s_next[:-1], axis=1)
    return np.concatenate([[0], np.cumsum(breaks)]).astype(np.int64)


def read_paper_file(
    path: str | Path, *, labelled: bool | None = None, domain: str | None = None
) -> PaperFile:
    """Read one file; `labelled=None` infers the label column from the field count's parity."""
    path = Path(path)
    data, lines = _parse_rows(path)
    width = data.shape[1]
    if labelled is None:
        labelled = width % 2 == 1
    extra = 3 if labelled else 2
    n2 = width - extra
    if n2 < 2 or n2 % 2:
        kind = "labelled (2n+3)" if labelled else "clean (2n+2)"
        msg = f"{path}:{lines[0]}: {width} fields cannot be a {kind} row of the authors' format"
        raise PaperDataError(msg)
    n = n2 // 2
    s, a, s_next, r = data[:, :n], data[:, n], data[:, n + 1 : 2 * n + 1], data[:, 2 * n + 1]
    _check_integral(path, lines, a, n + 1, "action")
    if labelled:
        label = data[:, 2 * n + 2]
        _check_integral(path, lines, label, 2 * n + 3, "label")
    else:
        label = np.zeros(len(data))
    episode = recover_episodes(s, s_next)
    starts = np.concatenate([[True], episode[1:] != episode[:-1]])
    idx = np.arange(len(data))
    step = idx - np.maximum.accumulate(np.where(starts, idx, 0))
    ends = np.concatenate([episode[1:] != episode[:-1], [True]])
    batch = TransitionBatch(
        domain=domain or path.parent.name,
        s=np.ascontiguousarray(s),
        a=a.astype(np.int64),
        s_next=np.ascontiguousarray(s_next),
        r=r.copy(),
        episode=episode,
        step=step.astype(np.int64),
        terminated=ends,  # the format does not say terminated vs truncated: ends are marked
        truncated=np.zeros(len(data), dtype=bool),
        label=label.astype(np.int64),
    )
    return PaperFile(path=path, state_dim=n, labelled=bool(labelled), batch=batch)


def _check_integral(
    path: Path, lines: list[int], values: NDArray[np.float64], col: int, what: str
) -> None:
    bad = np.flatnonzero((values != np.round(values)) | (values < 0))
    if bad.size:
        i = int(bad[0])
        msg = f"{path}:{lines[i]}: field {col} ({what}) is {values[i]:g}, expected an integer >= 0"
        raise PaperDataError(msg)


@dataclass(frozen=True)
class PaperFolder:
    """A folder holding `standard_transitions.txt` and attack files (a domain's experiment)."""

    path: Path
    domain: str
    folder: str

    @property
    def clean_path(self) -> Path:
        return self.path / CLEAN_FILE

    @property
    def validation_path(self) -> Path | None:
        p = self.path / VALIDATION_FILE
        return p if p.is_file() else None

    def attack_paths(self) -> list[Path]:
        """Attack files: the known stems first in the paper's order, then any other .txt."""
        known = [self.path / f"{stem}.txt" for stem in ATTACK_STEMS]
        found = [p for p in known if p.is_file()]
        skip = {CLEAN_FILE, VALIDATION_FILE} | {p.name for p in found}
        others = sorted(p for p in self.path.glob("*.txt") if p.name not in skip)
        return found + others


def discover_folders(root: str | Path) -> list[PaperFolder]:
    """Every folder under `root` (or `root` itself) that holds `standard_transitions.txt`."""
    root = Path(root)
    if not root.is_dir():
        msg = f"{root}: not a directory"
        raise PaperDataError(msg)
    leaves = sorted({p.parent for p in root.rglob(CLEAN_FILE)})
    if not leaves:
        msg = f"{root}: no folder holds {CLEAN_FILE}"
        raise PaperDataError(msg)
    out = []
    for leaf in leaves:
        domain = leaf.parent.name if leaf != root else leaf.name
        out.append(PaperFolder(path=leaf, domain=domain, folder=leaf.name))
    return out
