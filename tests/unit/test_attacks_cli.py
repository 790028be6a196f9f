"""`rlguard attack-table` and `rlguard train-attacker`: output format and argument errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rlguard.services.cli import main


def test_attack_table_writes_flat_records(tmp_path: Path) -> None:
    out = tmp_path / "t.json"
    code = main(
        [
            "attack-table",
            "--json",
            str(out),
            "--episodes",
            "1",
            "--domains",
            "grid",
            "--attacks",
            "uniform",
            "mo-0.7",
        ]
    )
    assert code == 0
    records = json.loads(out.read_text())
    assert [r["attack"] for r in records] == ["uniform", "mo-0.7"]
    for r in records:
        assert set(r) == {
            "domain",
            "attack",
            "episodes",
            "clean_return",
            "attacked_return",
            "attacked_fraction",
            "clean_return_std",
            "return_drop",
            "return_drop_se",
            "hurts",
            "clean_length",
            "attacked_length",
            "clean_goal_fraction",
            "attacked_goal_fraction",
            "clean_steps_to_goal",
            "attacked_steps_to_goal",
        }
        assert r["domain"] == "grid" and r["episodes"] == 1
        assert 0.0 <= r["attacked_fraction"] <= 1.0
        # The shipped grid victim walks a 13-step shortest path to the goal when clean.
        assert r["clean_return"] == 10.0 and r["clean_steps_to_goal"] == 13.0
        assert r["clean_goal_fraction"] == 1.0
        assert r["return_drop"] == r["clean_return"] - r["attacked_return"]
        assert r["return_drop_se"] is None and r["hurts"] is False  # one episode: no error bar
    assert records[0]["attacked_fraction"] == 1.0  # uniform attacks every step


def test_attack_table_skips_gradient_attacks_on_the_tabular_grid(tmp_path: Path) -> None:
    out = tmp_path / "t.json"
    assert (
        main(
            [
                "attack-table",
                "--json",
                str(out),
                "--episodes",
                "1",
                "--domains",
                "grid",
                "--attacks",
                "fgsm",
                "pgd",
            ]
        )
        == 0
    )
    assert json.loads(out.read_text()) == []


def test_attack_table_refuses_zero_episodes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["attack-table", "--json", str(tmp_path / "t.json"), "--episodes", "0"]) == 2
    assert "rlguard attack-table:" in capsys.readouterr().err


def test_train_attacker_refuses_a_weight_outside_0_1(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["train-attacker", "--env", "grid", "--w", "1.5"]) == 2
    assert "--w" in capsys.readouterr().err


def test_train_attacker_refuses_an_unknown_env(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["train-attacker", "--env", "pong", "--w", "0.2"])
    assert info.value.code == 2
