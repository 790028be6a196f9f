"""The authors' text format: rows of each format, episode recovery, bad input named."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rlguard.evaluation.errors import PaperDataError
from rlguard.evaluation.paper_data import discover_folders, read_paper_file, recover_episodes

FIXTURES = Path(__file__).resolve().parent.parent / "fixtures" / "paper_format"


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_grid_clean_rows(tmp_path: Path) -> None:
    """4 fields: n = 1 (one cell id); episodes split where s != previous s'."""
    path = _write(
        tmp_path,
        "standard_transitions.txt",
        "12, 3, 13, 0\n13, 1, 23, 0\n23, 3, 24, 10\n12, 3, 13, 0\n13, 3, 14, 10\n",
    )
    pf = read_paper_file(path)
    assert (pf.state_dim, pf.labelled) == (1, False)
    b = pf.batch
    assert b.s[:, 0].tolist() == [12, 13, 23, 12, 13]
    assert b.a[:, 0].tolist() == [3, 1, 3, 3, 3]
    assert b.s_next[:, 0].tolist() == [13, 23, 24, 13, 14]
    assert b.r.tolist() == [0, 0, 10, 0, 10]
    assert b.episode.tolist() == [0, 0, 0, 1, 1]
    assert b.step.tolist() == [0, 1, 2, 0, 1]
    assert b.terminated.tolist() == [False, False, True, False, True]
    assert (b.label == 0).all()


def test_grid_attack_rows(tmp_path: Path) -> None:
    """5 fields: n = 1 plus a label; the perturbed s' chains into the next row's s."""
    path = _write(tmp_path, "uniform.txt", "12, 3, 12, 0, 2\n12, 3, 22, 0, 1\n22, 3, 23, 0, 2\n")
    b = read_paper_file(path).batch
    assert b.label.tolist() == [2, 1, 2]
    assert b.episode.tolist() == [0, 0, 0]


def test_cartpole_rows(tmp_path: Path) -> None:
    """10 fields -> n = 4 (clean), 11 -> n = 4 with a label."""
    clean = _write(
        tmp_path,
        "c.txt",
        "0.012, 0.150, -0.020, -0.310, 1, 0.015, 0.345, -0.026, -0.608, 1.0\n"
        "0.015, 0.345, -0.026, -0.608, 0, 0.022, 0.151, -0.038, -0.323, -1.0\n",
    )
    pf = read_paper_file(clean)
    assert (pf.state_dim, pf.labelled, pf.n_episodes) == (4, False, 1)
    np.testing.assert_array_equal(pf.batch.s_next[1], [0.022, 0.151, -0.038, -0.323])
    assert pf.batch.r.tolist() == [1.0, -1.0]
    att = _write(
        tmp_path,
        "a.txt",
        "0.033, -0.120, 0.044, 0.210, 1, 0.510, 0.075, -0.090, 0.950, 1, 6\n"
        "-0.021, 0.064, 0.018, -0.115, 0, 0.008, -0.640, -0.395, 0.172, 0, 4\n",
    )
    pf = read_paper_file(att)
    assert (pf.state_dim, pf.labelled, pf.n_episodes) == (4, True, 2)
    assert pf.batch.label.tolist() == [6, 4]


def test_recover_episodes() -> None:
    """Chaining, on vectors: one differing component is enough to start a new episode."""
    s = np.array([[0.0, 0], [1, 1], [5, 5], [2, 2], [3, 9]])
    sn = np.array([[1.0, 1], [2, 2], [2, 2], [3, 3], [4, 4]])
    assert recover_episodes(s, sn).tolist() == [0, 0, 1, 1, 2]


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("1, 0, 2, 0\n2, 0, 3\n", ":2: 3 fields, expected 4 like line 1"),
        ("1, 0, 2, 0\n2, 0, x3, 0\n", ":2: field 3 ('x3') is not a number"),
        ("1, 0, 2, 0\n\n2, 0, nan, 0\n", ":3: field 3 ('nan') is not finite"),
        ("1, 0.5, 2, 0\n", ":1: field 2 (action) is 0.5"),
        ("1, 0, 2, 0, 1.5\n", ":1: field 5 (label) is 1.5"),
        ("1, 2\n", ":1: 2 fields cannot be a clean (2n+2) row"),
        ("\n\n", "no transitions (empty file)"),
    ],
)
def test_bad_input_names_file_and_line(tmp_path: Path, text: str, needle: str) -> None:
    """Ragged rows, non-numeric or non-finite fields, bad action/label: file and line named."""
    path = _write(tmp_path, "bad.txt", text)
    with pytest.raises(PaperDataError) as info:
        read_paper_file(path)
    assert str(path) in str(info.value)
    assert needle in str(info.value)


def test_missing_file_and_forced_label(tmp_path: Path) -> None:
    """A missing file is named; an even width forced to 'labelled' is refused."""
    with pytest.raises(PaperDataError, match="no such file"):
        read_paper_file(tmp_path / "none.txt")
    path = _write(tmp_path, "x.txt", "1, 0, 2, 0\n")
    with pytest.raises(PaperDataError, match="labelled"):
        read_paper_file(path, labelled=True)


def test_discover_fixture_tree() -> None:
    """Every folder holding standard_transitions.txt, with domain and folder names."""
    folders = discover_folders(FIXTURES)
    assert [(f.domain, f.folder) for f in folders] == [
        ("toy-cart", "noise-w-0.2"),
        ("toy-grid", "w-0.7"),
    ]
    assert [p.stem for p in folders[1].attack_paths()] == ["uniform", "multiobj"]
    with pytest.raises(PaperDataError, match="no folder holds"):
        discover_folders(Path(__file__).parent)
