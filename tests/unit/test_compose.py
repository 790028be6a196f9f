"""docker-compose.yml cannot run here (no engine): check that what it runs is valid."""

from __future__ import annotations

from pathlib import Path

import yaml

from services.cli import build_parser

REPO = Path(__file__).resolve().parents[2]


def test_every_compose_command_parses_and_its_files_exist() -> None:
    """Each service's command is a valid `rlguard` invocation; referenced files are shipped."""
    compose = yaml.safe_load((REPO / "docker-compose.yml").read_text())
    services = compose["services"]
    assert {"router", "monitor", "proxy", "victim", "env"} <= set(services)
    parser = build_parser()
    for name, service in services.items():
        args = parser.parse_args(service["command"])
        assert callable(args.func), name
        if name == "monitor":
            assert (REPO / args.partition).is_file()
        if name != "router":
            assert args.connect == ["tcp/router:7447"], name
    assert services["env"]["command"][services["env"]["command"].index("--await") + 1] == (
        "proxy,victim,monitor"
    )
