"""`rlguard acl --out DIR --runs run-0,run-1`: a deployment's router config and credentials,
least privilege per run.

Identities (usrpwd user names; with `--tls` also the client certificate's CN, and the router
requires both to match):

- per run R: `R.env`, `R.proxy`, `R.victim` and `R.monitor` may put only on run R's keys of
  their role: the env of run A cannot put into run B, the victim of A cannot stop B's env;
- for the deployment: `monitor` (a wildcard monitor: the monitor keys of every run),
  `operator` (every run's control keys), `observer` (reads only).

Every identity may subscribe to and receive every run's keys (reads are deployment-wide; a
run's traffic is not secret from another run of the same deployment). Puts, deletes,
queryables, replies and liveliness tokens are granted per run and role, default deny.

Layout (`DIR` is 0700, every secret 0600, written atomically): `DIR/router/` holds
`router.json5`, `users.txt` (and with `--tls` the router's certificate and key, `ca.pem`);
`DIR/<identity>/` holds `password` (and `<identity>.pem`, `<identity>.key`, `ca.pem`), the one
folder that identity's container mounts; `DIR/ca/ca.key` is mounted by nobody.
"""

from __future__ import annotations

import argparse
import json
import secrets
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rlguard.protocol.keys import check_run_id
from rlguard.services.commands.certs import (
    DEFAULT_HOSTS,
    CertsError,
    make_ca,
    private_folder,
    sign,
    write_secret,
)

#: Keys each role puts on, under `rlguard/<run>/` (each also with its `@adv/**` machinery:
#: an advanced publisher's cache queryable, replies and liveliness token).
PUBLISHED: dict[str, tuple[str, ...]] = {
    "monitor": ("monitor/score", "monitor/alarm", "error/monitor", "state/monitor"),
    "env": ("env/stream", "env/episode_end", "error/env", "state/env"),
    "proxy": ("perceived/stream", "truth", "env/action", "error/proxy", "state/proxy"),
    "victim": ("agent/action", "control/env", "error/victim", "state/victim",
               "recovery/victim"),
    "operator": ("control/*",),
}
#: Liveliness tokens each role declares, under `rlguard/<run>/`.
TOKENS: dict[str, tuple[str, ...]] = {
    "monitor": ("alive/monitor/*", "member/monitor/*"),
    "env": ("alive/env",), "proxy": ("alive/proxy",), "victim": ("alive/victim",),
    "operator": (), "observer": (),
}
RUN_ROLES = ("env", "proxy", "victim", "monitor")
DEPLOYMENT_ROLES = ("monitor", "operator", "observer")
ROUTER_LISTEN = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class Identity:
    name: str  # the usrpwd user name and the certificate's CN
    role: str
    run: str  # a run id, or `*` for every run of the deployment


def identities(runs: list[str]) -> list[Identity]:
    out = [Identity(role, role, "*") for role in DEPLOYMENT_ROLES]
    for run in runs:
        check_run_id(run)
        out += [Identity(f"{run}.{role}", role, run) for role in RUN_ROLES]
    return out


def _publish_rule(identity: Identity) -> dict[str, Any]:
    base = f"rlguard/{identity.run}"
    keys = [f"{base}/{key}" for key in PUBLISHED.get(identity.role, ())]
    keys += [f"{key}/@adv/**" for key in keys]
    keys += [f"{base}/{key}" for key in TOKENS[identity.role]]
    return {"id": f"publish-{identity.name}", "permission": "allow", "flows": ["ingress"],
            "messages": ["put", "delete", "declare_queryable", "reply", "liveliness_token"],
            "key_exprs": keys}


def router_config(runs: list[str], *, listen: list[str], users_file: str,
                  tls: dict[str, str] | None = None) -> dict[str, Any]:
    """The zenoh router config (JSON, which json5 reads) of a deployment of `runs`."""
    ids = identities(runs)
    read_keys = ["rlguard/**", "rlguard/*/*/@adv/**", "rlguard/*/*/*/@adv/**"]
    rules: list[dict[str, Any]] = [
        {"id": "read", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "query", "declare_liveliness_subscriber",
                      "liveliness_query"], "key_exprs": read_keys},
        {"id": "deliver", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete", "declare_subscriber", "query", "declare_queryable",
                      "reply", "liveliness_token", "declare_liveliness_subscriber",
                      "liveliness_query"], "key_exprs": read_keys},
    ]
    policies: list[dict[str, Any]] = [
        {"rules": ["read", "deliver"], "subjects": [i.name for i in ids]}]
    for identity in ids:
        # An advanced subscriber announces itself (a token under the key's `@adv/sub/`):
        # on its own run's keys only.
        base = f"rlguard/{identity.run}"
        rules.append({"id": f"announce-{identity.name}", "permission": "allow",
                      "flows": ["ingress"], "messages": ["liveliness_token"],
                      "key_exprs": [f"{base}/*/@adv/sub/**", f"{base}/*/*/@adv/sub/**"]})
        granted = [f"announce-{identity.name}"]
        if PUBLISHED.get(identity.role) or TOKENS[identity.role]:
            rules.append(_publish_rule(identity))
            granted.append(f"publish-{identity.name}")
        policies.append({"rules": granted, "subjects": [identity.name]})
    subjects = []
    for identity in ids:
        subject: dict[str, Any] = {"id": identity.name, "usernames": [identity.name]}
        if tls is not None:  # the fields of one subject combine as AND: password and CN
            subject["cert_common_names"] = [identity.name]
        subjects.append(subject)
    transport: dict[str, Any] = {"auth": {"usrpwd": {"dictionary_file": users_file}}}
    if tls is not None:
        transport["link"] = {"tls": {**tls, "enable_mtls": True}}
    return {
        "mode": "router",
        "listen": {"endpoints": listen},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": transport,
        "access_control": {"enabled": True, "default_permission": "deny", "rules": rules,
                           "subjects": subjects, "policies": policies},
    }


def make_deployment(out: Path, runs: list[str], *, listen: list[str] | None = None,
                    tls: bool = False, hosts: list[str] | None = None, days: int = 365,
                    router_dir: str | None = None) -> dict[str, str]:
    """Write the router's config and every identity's credentials; returns name -> password.

    `router_dir` is where the router finds its folder's files (default `out/router`; in a
    container, where that folder is mounted).
    """
    ids = identities(runs)
    private_folder(out)
    router = private_folder(out / "router")
    where = router_dir if router_dir is not None else str(router)
    passwords = {i.name: secrets.token_urlsafe(18) for i in ids}
    for identity in ids:
        write_secret(private_folder(out / identity.name) / "password",
                     passwords[identity.name] + "\n")
    write_secret(router / "users.txt",
                 "".join(f"{name}:{password}\n" for name, password in passwords.items()))
    tls_files = None
    if tls:
        ca = private_folder(out / "ca")
        make_ca(ca, days)
        sign(ca, "router", days, ["extendedKeyUsage=serverAuth"], hosts or list(DEFAULT_HOSTS))
        for name in ("router.pem", "router.key"):
            shutil.move(ca / name, router / name)
        shutil.copy(ca / "ca.pem", router / "ca.pem")
        for identity in ids:
            sign(ca, identity.name, days, ["extendedKeyUsage=clientAuth"])
            for name in (f"{identity.name}.pem", f"{identity.name}.key"):
                shutil.move(ca / name, out / identity.name / name)
            shutil.copy(ca / "ca.pem", out / identity.name / "ca.pem")
        tls_files = {"root_ca_certificate": f"{where}/ca.pem",
                     "listen_certificate": f"{where}/router.pem",
                     "listen_private_key": f"{where}/router.key"}
    default_listen = ROUTER_LISTEN.replace("tcp/", "tls/") if tls else ROUTER_LISTEN
    config = router_config(runs, listen=listen or [default_listen],
                           users_file=f"{where}/users.txt", tls=tls_files)
    header = ("// rlguard router of a deployment, written by `rlguard acl` (least privilege per"
              f" run: {', '.join(runs)}).\n")
    write_secret(router / "router.json5", header + json.dumps(config, indent=2) + "\n")
    return passwords


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser(
        "acl", help="write a deployment's router config and credentials, per-run grants")
    parser.add_argument("--out", type=Path, required=True, help="folder to write (made 0700)")
    parser.add_argument("--runs", required=True,
                        help="comma-separated run ids of the deployment (each gets its own env,"
                        " proxy, victim and monitor identities)")
    parser.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help=f"router endpoint (repeatable; default {ROUTER_LISTEN}: loopback)")
    parser.add_argument("--tls", action="store_true",
                        help="mTLS too: a dev CA, certificates whose CN is the identity; the "
                        "router then requires the password and the CN of the same identity")
    parser.add_argument("--host", action="append", default=None, dest="hosts",
                        help="with --tls: router addresses for its certificate's SANs")
    parser.add_argument("--router-dir", default=None,
                        help="where the router will find DIR/router (e.g. its mount point)")
    parser.add_argument("--days", type=int, default=365)
    parser.add_argument("--force", action="store_true", help="overwrite existing files")
    parser.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    runs = [r for r in args.runs.split(",") if r]
    if (args.out / "router").exists() and not args.force:
        print(f"rlguard acl: {args.out} already holds a deployment (--force overwrites)",
              file=sys.stderr)
        return 2
    try:
        passwords = make_deployment(args.out, runs, listen=args.listen, tls=args.tls,
                                    hosts=args.hosts, days=args.days,
                                    router_dir=args.router_dir)
    except (CertsError, OSError, ValueError) as exc:
        print(f"rlguard acl: {exc}", file=sys.stderr)
        return 2
    print(f"router config {args.out / 'router' / 'router.json5'} and {len(passwords)} "
          f"identities ({', '.join(sorted(passwords))}) written to {args.out}")
    return 0
