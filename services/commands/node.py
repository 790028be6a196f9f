"""`rlguard node env|proxy|victim|monitor`: run one node of the system on its own."""

from __future__ import annotations

import argparse
import signal
import threading
from pathlib import Path
from typing import Any

from pydantic import ValidationError
from pydantic_core import PydanticUndefined

from rlguard.services.arguments import detector_help, detector_name
from rlguard.services.runner import run_node
from rlguard.services.settings import (
    BusSettings,
    EnvNodeSettings,
    MonitorNodeSettings,
    ProxyNodeSettings,
    VictimNodeSettings,
    load_settings,
)

_IDENTITY_FIELDS = ("profile", "zenoh_config", "username", "password_file", "tls_root_ca",
                    "tls_certificate", "tls_private_key", "lease_ms")


def add_identity_arguments(parser: argparse.ArgumentParser) -> None:
    """The zenoh config file, profile and credentials (nodes and `rlguard router`)."""
    b = BusSettings
    parser.add_argument("--profile", choices=["dev", "secure"], default=None,
                        help="dev: no authentication; secure: usrpwd and/or mTLS credentials"
                        f" checked by the router's access control {default_help(b, 'profile')}")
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
                        help="session lease: a frozen node is declared gone after ~3/4 of it "
                        + default_help(b, "lease_ms"))


def identity_settings(args: argparse.Namespace) -> dict[str, Any]:
    """The BusSettings fields of `add_identity_arguments` that were given."""
    return {name: getattr(args, name) for name in _IDENTITY_FIELDS
            if getattr(args, name, None) is not None}


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    """The zenoh options every bus command shares (unset: the bus settings' defaults)."""
    parser.add_argument("--mode", choices=["peer", "client", "router"], default=None,
                        help=f"zenoh mode {default_help(BusSettings, 'mode')}")
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    parser.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="endpoint to connect to (repeatable) "
                        + default_help(BusSettings, "connect"))
    parser.add_argument("--connect-timeout", type=float, default=None, dest="connect_timeout_s",
                        help="seconds to wait for the router at start-up, retrying "
                        + default_help(BusSettings, "connect_timeout_s"))
    add_identity_arguments(parser)


def bus_settings(args: argparse.Namespace) -> BusSettings:
    return BusSettings(**bus_overrides(args))


def settings_error(exc: ValidationError) -> str:
    first = exc.errors()[0]
    where = ".".join(str(p) for p in first["loc"])
    return f"invalid setting {where}: {first['msg']}"


def default_help(cls: type[Any], name: str) -> str:
    """A field's default as help text: read from the settings, never restated here."""
    field = cls.model_fields[name]
    value = field.default_factory() if field.default_factory is not None else field.default
    return f"(default: {value})" if value is not PydanticUndefined else "(required)"


def bus_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The bus flags that were given, as nested settings values (the rest come from elsewhere)."""
    given: dict[str, Any] = {}
    if getattr(args, "mode", None) is not None:
        given["mode"] = args.mode
    if getattr(args, "listen", None):
        given["listen"] = args.listen
        if getattr(args, "connect", None) is None:
            given["connect"] = []  # a node that listens connects nowhere unless told
    if getattr(args, "connect", None) is not None:
        given["connect"] = args.connect
    if getattr(args, "connect_timeout_s", None) is not None:
        given["connect_timeout_s"] = args.connect_timeout_s
    given.update(identity_settings(args))
    return given


#: CLI flag dest -> settings field, per node (flags left out fall back to env, file, defaults).
_FIELDS: dict[str, tuple[str, ...]] = {
    "env": ("domain", "episodes", "seed", "await_nodes", "await_timeout_s", "action_timeout_s"),
    "proxy": ("domain", "attack", "seed", "attack_from_episode", "victim_checkpoint",
              "attack_epsilon", "attack_kappa", "attack_partition", "attack_detector"),
    "victim": ("domain", "checkpoint", "gate_on_monitor", "max_unscored", "monitor_timeout_s",
               "on_monitor_timeout", "on_monitor_loss", "expected_partition_id", "on_alarm",
               "partition", "metrics_port", "metrics_address"),
    "monitor": ("partition", "detector", "max_runs", "share_runs", "pool", "member_id",
                "state_every", "metrics_port", "metrics_address"),
}
_CLASSES: dict[str, type[Any]] = {"env": EnvNodeSettings, "proxy": ProxyNodeSettings,
                                  "victim": VictimNodeSettings, "monitor": MonitorNodeSettings}


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "node", help="run one node (env, proxy, victim, monitor), or env, proxy and victim together"
        " (colocated)",
        description="Run one node. Its settings come from the flags given, then RLGUARD_..."
        " environment variables (nested with __), then --config FILE (TOML), then defaults.")
    kinds = parser.add_subparsers(dest="node", metavar="NODE", required=True)
    suppress = {"argument_default": argparse.SUPPRESS}

    env = kinds.add_parser("env", help="the simulator: steps the domain, publishes transitions",
                           **suppress)
    _env_arguments(env)
    proxy = kinds.add_parser("proxy", help="the attacker-proxy between env and victim",
                             **suppress)
    _proxy_arguments(proxy)
    victim = kinds.add_parser("victim", help="the trained agent", **suppress)
    _victim_arguments(victim)
    # The three nodes of one host in one process: every flag of each (--domain and --seed are
    # the env's and the proxy's both, as the demo gives them).
    colocated = kinds.add_parser(
        "colocated",
        help="env, proxy and victim in one process on one session (the attack still applied"
        " between them): two network hops a gated step instead of five",
        description="The env, proxy and victim of one run in one process, on one zenoh session:"
        " each keeps its keys and messages, but what passes between them stays in the process"
        " (only the monitor's hops cross the router). The run ends with the env.", **suppress)
    _env_arguments(colocated)
    _proxy_arguments(colocated, common=False)
    _victim_arguments(colocated, common=False)
    monitor = kinds.add_parser("monitor", help="the detector: scores, alarms", **suppress)
    m = MonitorNodeSettings
    monitor.add_argument("--partition", type=Path,
                         help=f"partition file {default_help(m, 'partition')}")
    monitor.add_argument("--detector", type=detector_name, help=detector_help())
    monitor.add_argument("--max-runs", type=int,
                         help=f"runs whose state is kept at once {default_help(m, 'max_runs')}")
    monitor.add_argument("--share-runs", action="store_true",
                         help="share the wildcard's runs with the other members of the pool"
                         " alive (needs --run-id '*', the default); docs/scale-out.md")
    monitor.add_argument("--pool", help=f"the pool's name {default_help(m, 'pool')}")
    monitor.add_argument("--member-id",
                         help="this member's id in the pool, kept across restarts so a restart"
                         " takes back only its own runs (default: a random one)")
    monitor.add_argument("--state-every", type=int,
                         help="publish each run's evidence for a successor every N scored"
                         f" messages {default_help(m, 'state_every')}")

    for sub in (victim, colocated, monitor):
        sub.add_argument("--metrics-port", type=int, dest="metrics_port",
                         help="serve Prometheus metrics on http://ADDRESS:PORT/metrics (0: any"
                         " free port, logged) " + default_help(m, "metrics_port"))
        sub.add_argument("--metrics-address", dest="metrics_address",
                         help="address the metrics server binds "
                         + default_help(m, "metrics_address"))

    for sub in (env, proxy, victim, monitor, colocated):
        cls = _CLASSES.get(sub.prog.rsplit(" ", 1)[-1], EnvNodeSettings)
        sub.add_argument("--config", type=Path, default=None,
                         help="TOML settings file (top-level keys and a [node] table)")
        sub.add_argument("--run-id", dest="run_id", help=f"run id {default_help(cls, 'run_id')}")
        sub.add_argument("--idle-timeout", type=float, dest="idle_timeout_s",
                         help="seconds without work before stopping "
                         + default_help(cls, "idle_timeout_s"))
        add_bus_arguments(sub)
        sub.set_defaults(func=run)


def _env_arguments(env: argparse.ArgumentParser, common: bool = True) -> None:
    e = EnvNodeSettings
    if common:
        env.add_argument("--domain", help=f"domain name {default_help(e, 'domain')}")
        env.add_argument("--seed", type=int, help=f"env seed {default_help(e, 'seed')}")
    env.add_argument("--episodes", type=int, help=f"episodes to run {default_help(e, 'episodes')}")
    env.add_argument("--await", dest="await_nodes", type=lambda s: [n for n in s.split(",") if n],
                     help="comma-separated nodes that must be alive first ('' for none) "
                     + default_help(e, "await_nodes"))
    env.add_argument("--await-timeout", dest="await_timeout_s", type=float,
                     help=f"seconds to wait for them {default_help(e, 'await_timeout_s')}")
    env.add_argument("--action-timeout", dest="action_timeout_s", type=float,
                     help=f"seconds without an action {default_help(e, 'action_timeout_s')}")


def _proxy_arguments(proxy: argparse.ArgumentParser, common: bool = True) -> None:
    p = ProxyNodeSettings
    if common:
        proxy.add_argument("--domain", help=f"domain name {default_help(p, 'domain')}")
        proxy.add_argument("--seed", type=int, help=f"attack seed {default_help(p, 'seed')}")
    proxy.add_argument("--attack", help="none, uniform, strategic, qvalue, mo-0.2, mo-0.7, fgsm,"
                       f" pgd, evasive-greedy, evasive-offset, evasive-drift, evasive-learned "
                       f"{default_help(p, 'attack')}")
    proxy.add_argument("--attack-from-episode", type=int,
                       help="relay clean before this episode (attack_on/attack_off controls"
                       " switch it at the next episode start) "
                       + default_help(p, "attack_from_episode"))
    proxy.add_argument("--victim-checkpoint", type=Path,
                       help=f"the victim the attack targets {default_help(p, 'victim_checkpoint')}")
    proxy.add_argument("--attack-epsilon", type=float, help="evasive-*: budget in clean std "
                       + default_help(p, "attack_epsilon"))
    proxy.add_argument("--attack-kappa", type=float, help="evasive-*: keep the statistic <= "
                       f"kappa x threshold {default_help(p, 'attack_kappa')}")
    proxy.add_argument("--attack-partition", type=Path, help="evasive-*: the partition evaded "
                       "(default: the shipped <domain>.npz)")
    proxy.add_argument("--attack-detector", help="evasive-*: the detector evaded (default: the "
                       "partition's deployed one)")


def _victim_arguments(victim: argparse.ArgumentParser, common: bool = True) -> None:
    v = VictimNodeSettings
    if common:
        victim.add_argument("--domain", help=f"domain name {default_help(v, 'domain')}")
    victim.add_argument("--checkpoint", type=Path,
                        help=f"victim checkpoint {default_help(v, 'checkpoint')}")
    victim.add_argument("--no-gate", dest="gate_on_monitor", action="store_false",
                        help="act without waiting for the monitor's score of each step (at"
                        " most --max-unscored actions ahead of their verdicts)")
    victim.add_argument("--max-unscored", type=int,
                        help="with --no-gate: actions taken before their verdict, at most; the"
                        " next waits " + default_help(v, "max_unscored"))
    victim.add_argument("--monitor-timeout", type=float, dest="monitor_timeout_s",
                        help=f"seconds to wait for a score {default_help(v, 'monitor_timeout_s')}")
    victim.add_argument("--on-monitor-timeout", choices=["halt", "act"],
                        help=f"when no score comes {default_help(v, 'on_monitor_timeout')}")
    victim.add_argument("--on-monitor-loss", choices=["halt", "continue"],
                        help="no monitor of the trusted partition alive: suspend the agent and"
                        " pause the env until one is back (halt), or act unguarded (continue) "
                        + default_help(v, "on_monitor_loss"))
    victim.add_argument("--on-alarm", choices=["halt", "recover", "continue"],
                        help="an alarm halts the episode; recover: act on a reconstructed"
                        " observation while the monitor flags the stream (needs --partition);"
                        " continue: act on the observation anyway "
                        + default_help(v, "on_alarm"))
    victim.add_argument("--partition", type=Path,
                        help="the monitor's partition file, whose forward model reconstructs"
                        " under --on-alarm recover")
    victim.add_argument("--expected-partition-id",
                        help="trust only verdicts of this partition (default: the first"
                        " monitor seen alive pins it)")



def _settings(args: argparse.Namespace, kind: str | None = None) -> Any:
    kind = kind or args.node
    given = {name: getattr(args, name) for name in (*_FIELDS[kind], "run_id",
                                                      "idle_timeout_s") if hasattr(args, name)}
    bus = bus_overrides(args)
    if bus:
        given["bus"] = bus
    return load_settings(_CLASSES[kind], args.config, **given)


def run(args: argparse.Namespace) -> int:
    # SIGINT and SIGTERM end the loop: the node stops, closes its session and reports.
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        if args.node == "colocated":
            from rlguard.services.colocated import run_colocated

            settings = [_settings(args, kind) for kind in ("env", "proxy", "victim")]
            every = run_colocated(settings, settings[0].bus, stop,
                                  lambda node: print(node.describe(), flush=True))
        else:
            every = {args.node: run_node(_settings(args), stop,
                                         lambda node: print(node.describe(), flush=True))}
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    for name, stats in every.items():
        rejected = ", ".join(f"{c}: {n}" for c, n in sorted(stats.errors_by_channel.items()))
        print(f"{name} node done: received {stats.received}, published {stats.published}, "
              f"rejected {stats.errors}" + (f" ({rejected})" if rejected else ""), flush=True)
    return 0
