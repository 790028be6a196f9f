"""CLI edges: wrong arguments and bad files give a clear message and a non-zero exit."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from rlguard.services.cli import main


def test_unknown_command_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    """argparse refuses an unknown sub-command."""
    with pytest.raises(SystemExit) as info:
        main(["teleport"])
    assert info.value.code == 2
    assert "invalid choice" in capsys.readouterr().err


def test_monitor_with_corrupt_partition_is_a_clear_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A corrupt partition file stops the monitor at start with a message naming the file."""
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a partition")
    code = main(["node", "monitor", "--partition", str(bad), "--connect", "tcp/127.0.0.1:1"])
    assert code == 2
    err = capsys.readouterr().err
    assert "rlguard node monitor:" in err
    assert "bad.npz" in err


def test_invalid_run_id_is_rejected(capsys: pytest.CaptureFixture[str]) -> None:
    """A run id with a key separator is refused before any session opens."""
    code = main(["node", "env", "--run-id", "a/b"])
    assert code == 2
    assert "invalid setting run_id" in capsys.readouterr().err


def test_invalid_endpoint_is_rejected(capsys: pytest.CaptureFixture[str]) -> None:
    """A malformed endpoint is a settings error, not a zenoh crash."""
    code = main(["node", "victim", "--connect", "127.0.0.1:7447"])
    assert code == 2
    assert "invalid setting bus.connect.0" in capsys.readouterr().err


def test_demo_with_missing_partition(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """The demo names a partition file that does not exist."""
    code = main(["demo", "--partition", str(tmp_path / "none.npz")])
    assert code == 1
    assert "none.npz" in capsys.readouterr().err


def test_no_router_is_a_clear_error(capsys: pytest.CaptureFixture[str]) -> None:
    """A node that cannot reach a router says so and exits 2."""
    code = main(["node", "victim", "--connect", "tcp/127.0.0.1:1"])
    assert code == 2
    assert "Is a router running" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["collect", "fit", "record", "replay", "score", "control",
                                     "alarms", "watch", "router", "demo"])
def test_every_command_has_help(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    """`rlguard COMMAND --help` exits 0 and describes the command's options."""
    with pytest.raises(SystemExit) as info:
        main([command, "--help"])
    assert info.value.code == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: rlguard {command}")
    assert "options:" in text and "--" in text.split("options:", 1)[1]


@pytest.mark.parametrize("command", [["alive", "--nodes", "monitor"], ["alarms"], ["watch", "r"],
                                     ["record", "--run-id", "r", "--out", "x.mcap"]])
def test_every_command_reports_bad_settings_in_one_line(
    command: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    """The one handler in `main`: named after the command, exit 2, no traceback."""
    code = main([*command, "--connect", "nonsense"])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"rlguard {command[0]}: invalid setting ")
    assert "Traceback" not in err


def test_help_loads_no_agent_framework() -> None:
    """`rlguard --help` builds every command's parser without importing torch (seconds of
    start-up): defaults come from light modules, victims load when a command runs."""
    code = ("import runpy, sys, contextlib, io\n"
            "sys.argv = ['rlguard', '--help']\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try:\n"
            "        runpy.run_module('rlguard', run_name='__main__')\n"
            "    except SystemExit:\n"
            "        pass\n"
            "print(sorted(m for m in ('torch', 'stable_baselines3') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120, check=True)
    assert done.stdout.strip() == "[]", done.stdout + done.stderr
