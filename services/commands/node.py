"""`rlguard node env|proxy|victim|monitor`: run one node of the system on its own."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from protocol import RlguardError
from services.arguments import detector_help, detector_name
from services.runner import run_node
from services.settings import (
    DEFAULT_ENDPOINT,
    BusSettings,
    EnvNodeSettings,
    MonitorNodeSettings,
    ProxyNodeSettings,
    VictimNodeSettings,
)


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The zenoh options every bus command shares."""
    parser.add_argument("--mode", choices=["peer", "client", "router"], default="client")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help=f"endpoint to connect to (repeatable; default {DEFAULT_ENDPOINT})")


def bus_settings(args: argparse.Namespace) -> BusSettings:
    connect = args.connect if args.connect is not None else ([] if args.listen else
                                                             [DEFAULT_ENDPOINT])
    return BusSettings(mode=args.mode, listen=args.listen, connect=connect)


def settings_error(exc: ValidationError) -> str:
    first = exc.errors()[0]
    where = ".".join(str(p) for p in first["loc"])
    return f"invalid setting {where}: {first['msg']}"


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser("node", help="run one node (env, proxy, victim, monitor)")
    kinds = parser.add_subparsers(dest="node", metavar="NODE", required=True)

    env = kinds.add_parser("env", help="the simulator: steps the domain, publishes transitions")
    env.add_argument("--domain", default="cartpole")
    env.add_argument("--episodes", type=int, default=10)
    env.add_argument("--seed", type=int, default=0)
    env.add_argument("--await", dest="await_nodes", default="proxy,victim",
                     help="comma-separated nodes that must be alive first ('' for none)")

    proxy = kinds.add_parser("proxy", help="the attacker-proxy between env and victim")
    proxy.add_argument("--domain", default="cartpole")
    proxy.add_argument("--attack", default="uniform",
                       help="none, uniform, strategic, qvalue, mo-0.2, mo-0.7, fgsm, pgd")
    proxy.add_argument("--seed", type=int, default=0)
    proxy.add_argument("--attack-from-episode", type=int, default=0,
                       help="relay clean before this episode (attack_on/attack_off controls"
                       " switch it at the next episode start)")
    proxy.add_argument("--victim-checkpoint", type=Path, default=None)

    victim = kinds.add_parser("victim", help="the trained agent")
    victim.add_argument("--domain", default="cartpole")
    victim.add_argument("--checkpoint", type=Path, default=None)
    victim.add_argument("--no-gate", dest="gate_on_monitor", action="store_false",
                        help="act without waiting for the monitor's score of each step")
    victim.add_argument("--monitor-timeout", type=float, default=5.0, dest="monitor_timeout_s")
    victim.add_argument("--on-monitor-timeout", choices=["halt", "act"], default="halt")

    monitor = kinds.add_parser("monitor", help="the detector: scores, alarms")
    monitor.add_argument("--partition", type=Path, required=True)
    monitor.add_argument("--detector", type=detector_name, default=None, help=detector_help())

    for sub in (env, proxy, victim, monitor):
        sub.add_argument("--run-id", default="*" if sub is monitor else "run-0")
        sub.add_argument("--idle-timeout", type=float, default=None, dest="idle_timeout_s")
        add_bus_arguments(sub)
        sub.set_defaults(func=run)


def _settings(args: argparse.Namespace) -> Any:
    common: dict[str, Any] = {"run_id": args.run_id, "bus": bus_settings(args)}
    if args.idle_timeout_s is not None:
        common["idle_timeout_s"] = args.idle_timeout_s
    if args.node == "env":
        awaited = [n for n in args.await_nodes.split(",") if n]
        return EnvNodeSettings(domain=args.domain, episodes=args.episodes, seed=args.seed,
                               await_nodes=awaited, **common)
    if args.node == "proxy":
        return ProxyNodeSettings(domain=args.domain, attack=args.attack, seed=args.seed,
                                 attack_from_episode=args.attack_from_episode,
                                 victim_checkpoint=args.victim_checkpoint, **common)
    if args.node == "victim":
        return VictimNodeSettings(domain=args.domain, checkpoint=args.checkpoint,
                                  gate_on_monitor=args.gate_on_monitor,
                                  monitor_timeout_s=args.monitor_timeout_s,
                                  on_monitor_timeout=args.on_monitor_timeout, **common)
    return MonitorNodeSettings(partition=args.partition, detector=args.detector, **common)


def run(args: argparse.Namespace) -> int:
    try:
        settings = _settings(args)
        stats = run_node(settings)
    except ValidationError as exc:
        print(f"rlguard node {args.node}: {settings_error(exc)}", file=sys.stderr)
        return 2
    except RlguardError as exc:
        print(f"rlguard node {args.node}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    rejected = ", ".join(f"{c}: {n}" for c, n in sorted(stats.errors_by_channel.items()))
    print(f"{args.node} node done: received {stats.received}, published {stats.published}, "
          f"rejected {stats.errors}" + (f" ({rejected})" if rejected else ""), flush=True)
    return 0
