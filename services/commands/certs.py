"""`rlguard certs --out DIR`: dev credentials for the secure profile (never for production).

It writes a dev CA, a router certificate (SANs for the addresses nodes connect to), one client
certificate per identity (the CN is the identity the router's access control matches), and
usrpwd credentials: `users.txt` for the router and `<identity>.password` for each node.
Made with the `openssl` command line tool.
"""

from __future__ import annotations

import argparse
import os
import secrets
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

#: The identities of config/router-secure.json5.
IDENTITIES = ("monitor", "env", "proxy", "victim", "operator", "observer")
DEFAULT_HOSTS = ("localhost", "router", "127.0.0.1")


class CertsError(Exception):
    """openssl is missing or failed."""


def register(subparsers: Any) -> None:
    parser = subparsers.add_parser("certs", help="make dev credentials for the secure profile")
    parser.add_argument("--out", type=Path, required=True, help="folder to write them into")
    parser.add_argument("--host", action="append", default=None, dest="hosts",
                        help="router address nodes connect to, for its certificate's SANs"
                        f" (repeatable; default {', '.join(DEFAULT_HOSTS)})")
    parser.add_argument("--days", type=int, default=365)
    parser.add_argument("--force", action="store_true", help="overwrite existing files")
    parser.set_defaults(func=run)


def _openssl(*args: str) -> None:
    # umask 077: a key openssl writes is never readable by others, not even for a moment.
    result = subprocess.run(["openssl", *args], capture_output=True, text=True, check=False,
                            umask=0o077)
    if result.returncode != 0:
        msg = f"openssl {args[0]} failed: {result.stderr.strip()[-500:]}"
        raise CertsError(msg)


def private_folder(path: Path) -> Path:
    """`path` as a folder only its owner may enter (0700), made if missing."""
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    path.chmod(0o700)
    return path


def write_secret(path: Path, text: str) -> None:
    """Write `text` to `path` atomically, created 0600: no moment where others can read it,
    and no half-written file (a temporary file in the same folder, then renamed)."""
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _san(hosts: list[str]) -> str:
    names = []
    for host in hosts:
        kind = "IP" if host.replace(".", "").isdigit() or ":" in host else "DNS"
        names.append(f"{kind}:{host}")
    return "subjectAltName=" + ",".join(names)


def make_ca(out: Path, days: int) -> None:
    """A dev CA: `out/ca.pem` and `out/ca.key` (0600)."""
    if shutil.which("openssl") is None:
        msg = "the openssl command is needed to make certificates"
        raise CertsError(msg)
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
             "-nodes", "-keyout", str(out / "ca.key"), "-out", str(out / "ca.pem"),
             "-days", str(days), "-subj", "/CN=rlguard dev CA")
    (out / "ca.key").chmod(0o600)


def sign(out: Path, name: str, days: int, extensions: list[str],
         hosts: list[str] | None = None) -> None:
    """A key and a certificate signed by the CA in `out`, with CN=`name` (and SANs for
    `hosts`): an X.509 v3 certificate (TLS stacks refuse v1)."""
    key, csr, cert = out / f"{name}.key", out / f"{name}.csr", out / f"{name}.pem"
    ext = out / f"{name}.ext"
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={name}")
    extra = [_san(hosts)] if hosts else []
    ext.write_text("\n".join(["basicConstraints=critical,CA:FALSE",
                              "keyUsage=critical,digitalSignature", *extra, *extensions]) + "\n")
    try:
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(out / "ca.pem"), "-CAkey",
                 str(out / "ca.key"), "-CAcreateserial", "-days", str(days), "-out", str(cert),
                 "-extfile", str(ext))
    finally:
        csr.unlink(missing_ok=True)
        ext.unlink(missing_ok=True)
    key.chmod(0o600)


def make_credentials(out: Path, hosts: list[str], days: int = 365) -> dict[str, str]:
    """Write the CA, certificates and passwords into `out` (0700, secrets 0600 atomically);
    returns user -> password."""
    private_folder(out)
    make_ca(out, days)
    sign(out, "router", days, ["extendedKeyUsage=serverAuth"], hosts)
    passwords = {}
    for identity in IDENTITIES:
        sign(out, identity, days, ["extendedKeyUsage=clientAuth"])
        passwords[identity] = secrets.token_urlsafe(18)
        write_secret(out / f"{identity}.password", passwords[identity] + "\n")
    write_secret(out / "users.txt",
                 "".join(f"{user}:{password}\n" for user, password in passwords.items()))
    return passwords


def run(args: argparse.Namespace) -> int:
    if (args.out / "ca.pem").exists() and not args.force:
        print(f"rlguard certs: {args.out} already holds credentials (--force overwrites)",
              file=sys.stderr)
        return 2
    try:
        make_credentials(args.out, args.hosts or list(DEFAULT_HOSTS), args.days)
    except (CertsError, OSError) as exc:
        print(f"rlguard certs: {exc}", file=sys.stderr)
        return 2
    print(f"dev CA, router and {len(IDENTITIES)} identity certificates, users.txt and "
          f"password files written to {args.out} (dev only: keep them out of version control)")
    return 0
