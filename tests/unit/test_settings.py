"""Node settings: CLI flags over RLGUARD_ environment variables over the TOML file over defaults."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from rlguard.services.cli import build_parser
from rlguard.services.commands.node import _settings
from rlguard.services.settings import (
    ConfigFileError,
    EnvNodeSettings,
    MonitorNodeSettings,
    ProxyNodeSettings,
    load_settings,
)

CONFIG = """
run_id = "lab-1"
domain = "acrobot"
seed = 4
[bus]
mode = "peer"
connect = ["tcp/10.0.0.1:7447"]
[env]
episodes = 3
[monitor]
partition = "monitor/partitions/acrobot.npz"
detector = "mahalanobis/cusum-1"
"""


@pytest.fixture
def config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    for name in ("RLGUARD_SEED", "RLGUARD_RUN_ID", "RLGUARD_BUS__CONNECT", "RLGUARD_EPISODES"):
        monkeypatch.delenv(name, raising=False)
    path = tmp_path / "rlguard.toml"
    path.write_text(CONFIG)
    return path


def _node(*argv: str) -> object:
    return _settings(build_parser().parse_args(["node", *argv]))


def test_file_shared_keys_and_node_tables(config: Path) -> None:
    """Top-level keys go to every node that has them; a node's table to that node only."""
    env = load_settings(EnvNodeSettings, config)
    assert (env.run_id, env.domain, env.seed, env.episodes) == ("lab-1", "acrobot", 4, 3)
    assert env.bus.mode == "peer" and env.bus.connect == ["tcp/10.0.0.1:7447"]
    monitor = load_settings(MonitorNodeSettings, config)
    assert monitor.detector == "mahalanobis/cusum-1"
    assert monitor.partition == Path("monitor/partitions/acrobot.npz")
    assert monitor.run_id == "lab-1"  # not the monitor's default '*'
    proxy = load_settings(ProxyNodeSettings, config)
    assert proxy.attack == "uniform"  # the default: the file does not say


def test_environment_beats_file_and_flags_beat_both(config: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """RLGUARD_SEED overrides the file; --seed overrides RLGUARD_SEED; bus values merge."""
    monkeypatch.setenv("RLGUARD_SEED", "9")
    monkeypatch.setenv("RLGUARD_BUS__CONNECT", '["tcp/10.0.0.2:7447"]')
    env = load_settings(EnvNodeSettings, config)
    assert env.seed == 9 and env.bus.connect == ["tcp/10.0.0.2:7447"]
    assert env.bus.mode == "peer"  # the file's, merged under the environment's connect
    flagged = _node("env", "--config", str(config), "--seed", "11",
                    "--connect", "tcp/10.0.0.3:7447")
    assert isinstance(flagged, EnvNodeSettings)
    assert flagged.seed == 11 and flagged.bus.connect == ["tcp/10.0.0.3:7447"]
    assert flagged.episodes == 3 and flagged.bus.mode == "peer"


def test_flags_left_out_fall_back_to_the_settings_defaults() -> None:
    """The CLI passes only what was given: the rest are the settings' own defaults."""
    assert _node("env") == EnvNodeSettings()
    assert _node("proxy", "--attack", "strategic") == ProxyNodeSettings(attack="strategic")
    assert build_parser().parse_args(["node", "env"]).__dict__.keys() >= {"config"}
    assert not hasattr(build_parser().parse_args(["node", "env"]), "episodes")


def test_registries_and_unknown_keys_are_clear_errors(config: Path, tmp_path: Path) -> None:
    """Domain and attack come from their registries; a key no node has is named."""
    with pytest.raises(ValidationError, match="unknown domain 'pong'; known: acrobot"):
        EnvNodeSettings(domain="pong")
    with pytest.raises(ValidationError, match="unknown attack 'laser'"):
        ProxyNodeSettings(attack="laser")
    bad = tmp_path / "bad.toml"
    bad.write_text('episodez = 3\n[env]\nseed = 1\n')
    with pytest.raises(ConfigFileError, match=r"no node has the setting\(s\) \['episodez'\]"):
        load_settings(EnvNodeSettings, bad)
    broken = tmp_path / "broken.toml"
    broken.write_text("seed = \n")
    with pytest.raises(ConfigFileError, match=r"broken\.toml"):
        load_settings(EnvNodeSettings, broken)
    with pytest.raises(ValidationError, match="episodes"):
        load_settings(EnvNodeSettings, None, episodes=0)


def test_guard_settings_come_from_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """A guarded agent's settings: explicit arguments over RLGUARD_ variables over defaults."""
    from rlguard.services.client import Guard

    monkeypatch.setenv("RLGUARD_SCORE_TIMEOUT_S", "0.75")
    monkeypatch.setenv("RLGUARD_RUN_ID", "from-env")
    monkeypatch.setenv("RLGUARD_BUS__MODE", "peer")
    guard = Guard(connect=["tcp/10.0.0.9:7447"], on_monitor_loss="continue")
    settings = guard.settings
    assert settings.score_timeout_s == 0.75 and settings.run_id == "from-env"
    assert settings.bus.mode == "peer" and settings.bus.connect == ["tcp/10.0.0.9:7447"]
    assert settings.on_monitor_loss == "continue"
    assert Guard(run_id="explicit").settings.run_id == "explicit"
    assert guard.bus is None  # nothing opened before open() / `with`
