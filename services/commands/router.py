"""`rlguard router`: the zenoh router every node connects to (the same json5 as `zenohd -c`)."""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from rlguard.protocol import RlguardError
from rlguard.services.bus import Bus
from rlguard.services.commands.node import add_identity_arguments, identity_settings
from rlguard.services.settings import DEFAULT_ENDPOINT, BusSettings


def register(subparsers: Any) -> None:
    router = subparsers.add_parser("router", help="run the zenoh router every node connects to")
    router.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                        help=f"endpoint to listen on (repeatable; default {DEFAULT_ENDPOINT},"
                        " or the config file's)")
    router.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                        help="another router to connect to (repeatable): routers connected so "
                        "form a mesh, and a client of any one reaches every node "
                        "(docs/scale-out.md)")
    router.add_argument("--duration", type=float, default=None,
                        help="stop after this many seconds (default: until SIGINT/SIGTERM)")
    router.add_argument("--users", type=Path, default=None, dest="usrpwd_dictionary",
                        help="usrpwd dictionary (user:password lines), over the config file's")
    add_identity_arguments(router)
    router.set_defaults(func=run_router)


def router_settings(args: argparse.Namespace) -> BusSettings:
    """The router's bus settings; a config file's own endpoints stand unless --listen is given."""
    listen = args.listen or ([] if args.zenoh_config is not None else [DEFAULT_ENDPOINT])
    return BusSettings(mode="router", listen=listen, connect=args.connect or [],
                       usrpwd_dictionary=args.usrpwd_dictionary, **identity_settings(args))


def run_router(args: argparse.Namespace) -> int:
    settings = router_settings(args)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        bus = Bus(settings)
    except RlguardError as exc:
        print(f"rlguard router: {exc}", file=sys.stderr)
        return 2
    with bus:
        # Its own token, so `rlguard status` lists the routers of the mesh.
        bus.announce("*", "router", str(bus.session.zid()))
        where = ", ".join(settings.listen) or f"the endpoints of {settings.zenoh_config}"
        mesh = f", connecting to {', '.join(settings.connect)}" if settings.connect else ""
        print(f"rlguard router listening on {where}{mesh} (profile {settings.profile})",
              flush=True)
        stop.wait(args.duration)
    return 0
