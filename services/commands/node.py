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


def add_identity_arguments(parser: argparse.ArgumentParser) -> None:
    """The zenoh config file, profile and credentials (nodes and `rlguard router`)."""
    parser.add_argument("--profile", choices=["dev", "secure"], default="dev",
                        help="dev: no authentication; secure: usrpwd and/or mTLS credentials"
                        " checked by the router's access control")
    parser.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE",
                        help="zenoh json5 config to start from (the endpoints and credentials"
                        " given here are merged over it)")
    parser.add_argument("--user", default=None, dest="username",
                        help="usrpwd user name: the identity the router's access control sees")
    parser.add_argument("--password-file", type=Path, default=None,
                        help="file holding the usrpwd password (kept out of argv)")
    parser.add_argument("--tls-ca", type=Path, default=None, dest="tls_root_ca",
                        help="mTLS: the CA certificate (PEM)")
    parser.add_argument("--tls-cert", type=Path, default=None, dest="tls_certificate",
                        help="mTLS: this node's certificate (PEM); its CN is its identity")
    parser.add_argument("--tls-key", type=Path, default=None, dest="tls_private_key",
                        help="mTLS: this node's private key (PEM)")
    parser.add_argument("--lease-ms", type=int, default=None,
                        help="session lease: a frozen node is declared gone after ~3/4 of it")


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The zenoh options every bus command shares."""
    parser.add_argument("--mode", choices=["peer", "client", "router"], default="client")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help=f"endpoint to connect to (repeatable; default {DEFAULT_ENDPOINT})")
    parser.add_argument("--connect-timeout", type=float, default=None, dest="connect_timeout_s",
                        help="seconds to wait for the router at start-up (retrying)")
    add_identity_arguments(parser)


def identity_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The BusSettings fields of `add_identity_arguments` (unset ones keep their defaults)."""
    fields = {name: getattr(args, name) for name in (
        "profile", "zenoh_config", "username", "password_file", "tls_root_ca",
        "tls_certificate", "tls_private_key")}
    if args.lease_ms is not None:
        fields["lease_ms"] = args.lease_ms
    return fields


def bus_settings(args: argparse.Namespace) -> BusSettings:
    connect = args.connect if args.connect is not None else ([] if args.listen else
                                                             [DEFAULT_ENDPOINT])
    extra = identity_settings(args)
    if args.connect_timeout_s is not None:
        extra["connect_timeout_s"] = args.connect_timeout_s
    return BusSettings(mode=args.mode, listen=args.listen, connect=connect, **extra)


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
    victim.add_argument("--on-monitor-loss", choices=["halt", "continue"], default="halt",
                        help="no monitor of the trusted partition alive: suspend the agent and"
                        " pause the env until one is back (halt), or act unguarded (continue)")
    victim.add_argument("--expected-partition-id", default=None,
                        help="trust only verdicts of this partition (default: the first"
                        " monitor seen alive pins it)")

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
                                  on_monitor_timeout=args.on_monitor_timeout,
                                  on_monitor_loss=args.on_monitor_loss,
                                  expected_partition_id=args.expected_partition_id, **common)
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
