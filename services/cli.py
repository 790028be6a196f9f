"""The `rlguard` command line: every module in `rlguard.services.commands` adds one sub-command."""

from __future__ import annotations

import argparse
import importlib
import logging
import pkgutil
import sys

from pydantic import ValidationError

from rlguard.protocol.errors import RlguardError
from rlguard.services import commands
from rlguard.services.commands.node import settings_error


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rlguard",
        description="Clustering-based detection of adversarial attacks on RL agents, over zenoh.",
    )
    parser.add_argument("--log-level", default="WARNING",
                        choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module_info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        module = importlib.import_module(f"{commands.__name__}.{module_info.name}")
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=args.log_level, format="%(asctime)s %(name)s %(levelname)s: %(message)s"
    )
    try:
        return int(args.func(args))
    except ValidationError as exc:  # settings: flags, environment, the config file
        print(f"{_name(args)}: {settings_error(exc)}", file=sys.stderr)
        return 2
    except RlguardError as exc:  # bad input, files, the bus: a clear line, not a traceback
        print(f"{_name(args)}: {exc}", file=sys.stderr)
        return 2


def _name(args: argparse.Namespace) -> str:
    """The command as typed: `rlguard alarms`, `rlguard node monitor`."""
    node = getattr(args, "node", None) if args.command == "node" else None
    return " ".join(["rlguard", args.command, *([node] if node else [])])


if __name__ == "__main__":
    sys.exit(main())
