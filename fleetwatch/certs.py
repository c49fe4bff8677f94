"""``fleetwatch certs``: a certificate authority and one certificate per bus identity, for mTLS.

Each fleet process is one identity on the bus (``fleet.roles``: ``robot-r1``, ``detector-d1``, ``store``,
``monitor``) and the hub's router is ``hub``; the certificate of an identity carries it as its common
name, which is the subject the router's access control matches (``[bus.acl]``). Files, in ``--out``
(default ``[bus.tls] certificates``)::

    ca.pem  ca.key            the CA (keep ca.key off the robots: whoever holds it can mint identities)
    hub.pem hub.key           the router's server certificate: DNS/IP names of the hub (``--host``)
    <identity>.pem/.key       one client certificate per identity

The recipe is ``openssl`` (present on every Debian/Ubuntu host, and a dependency of none of our
packages): ECDSA P-256 keys, SHA-256 signatures, keys written 0600. Existing files are kept (a second run
adds what is missing, e.g. a new robot), unless ``--force``.
"""

from __future__ import annotations

import argparse
import ipaddress
import os
import secrets
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Iterable, Sequence
from pathlib import Path

from fleet import config, roles
from fleet.conf import ConfigError
from fleet.config import FleetConfig
from fleetwatch import args as common

CA_DAYS = 3650
LEAF_DAYS = 825  # what browsers and most TLS stacks still accept for a leaf


class CertError(ConfigError):
    """``openssl`` is missing or refused a step; the message names the step and its output."""


def _openssl(*argv: str) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise CertError("`openssl` is not on PATH; install it (apt-get install openssl) to make certificates")
    r = subprocess.run([exe, *argv], capture_output=True, text=True, check=False)
    if r.returncode != 0:
        raise CertError(f"openssl {argv[0]} failed ({r.returncode}): {r.stderr.strip() or r.stdout.strip()}")


def _new_key(path: Path) -> None:
    _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", str(path))
    path.chmod(0o600)


def make_ca(out: Path, name: str, days: int = CA_DAYS) -> tuple[Path, Path]:
    """A self-signed CA (``ca.pem``, ``ca.key``) in ``out``; an existing one is reused."""
    out.mkdir(parents=True, exist_ok=True)
    cert, key = out / "ca.pem", out / "ca.key"
    if cert.is_file() and key.is_file():
        return cert, key
    _new_key(key)
    _openssl("req", "-x509", "-new", "-key", str(key), "-out", str(cert), "-days", str(days), "-sha256",
             "-subj", f"/CN={name}", "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    return cert, key


def _san(hosts: Iterable[str]) -> str:
    out = []
    for h in dict.fromkeys(hosts):
        try:
            ipaddress.ip_address(h)
            out.append(f"IP:{h}")
        except ValueError:
            out.append(f"DNS:{h}")
    return ",".join(out)


def make_leaf(out: Path, identity: str, ca: tuple[Path, Path], hosts: Sequence[str] = (),
              days: int = LEAF_DAYS) -> tuple[Path, Path]:
    """``<identity>.pem`` / ``.key`` signed by ``ca``: CN = identity (the ACL subject), usable as client
    and as server (a member that listens, ``--listen``), with ``hosts`` as subject alternative names."""
    roles.check_identity(identity, "certificate identity")
    cert, key = out / f"{identity}.pem", out / f"{identity}.key"
    ext = ["basicConstraints=critical,CA:FALSE", "keyUsage=critical,digitalSignature,keyEncipherment",
           "extendedKeyUsage=serverAuth,clientAuth", f"subjectAltName={_san([identity, *hosts])}"]
    _new_key(key)
    with tempfile.TemporaryDirectory() as tmp:
        csr, extfile = Path(tmp) / "leaf.csr", Path(tmp) / "leaf.ext"
        extfile.write_text("\n".join(ext) + "\n")
        _openssl("req", "-new", "-key", str(key), "-out", str(csr), "-subj", f"/CN={identity}")
        _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca[0]), "-CAkey", str(ca[1]), "-out", str(cert),
                 "-days", str(days), "-sha256", "-set_serial", f"0x{secrets.token_hex(16)}",
                 "-extfile", str(extfile))
    return cert, key


def hub_hosts(conf: FleetConfig, extra: Sequence[str] = ()) -> list[str]:
    """Names the hub's certificate must carry: the hosts of ``[bus] listen`` / ``connect`` (where the
    members reach it), ``localhost`` and ``127.0.0.1``, and ``extra``."""
    hosts = ["localhost", "127.0.0.1"]
    for ep in [*conf.bus.listen, *conf.bus.connect]:
        addr = ep.split("/", 1)[-1].split("#", 1)[0].rsplit(":", 1)[0].strip("[]")
        if addr and addr not in ("0.0.0.0", "::"):
            hosts.append(addr)
    return [*hosts, *extra]


def make_all(conf: FleetConfig, out: Path, *, hosts: Sequence[str] = (), extra: Sequence[str] = (),
             force: bool = False) -> list[Path]:
    """The CA, the hub's certificate and one per identity of the fleet (``roles.identities``) plus
    ``extra`` identities; returns the certificates written (existing ones are kept unless ``force``)."""
    if force:
        for p in out.glob("*.pem"):
            p.unlink()
        for p in out.glob("*.key"):
            p.unlink()
    new_ca = not (out / "ca.pem").is_file()
    ca = make_ca(out, f"fleetwatch CA {conf.site}")
    written = [ca[0]] if new_ca else []
    wanted = [(roles.HUB, hub_hosts(conf, hosts))] + [(i, []) for i in [*roles.identities(conf), *extra]]
    for identity, names in wanted:
        if (out / f"{identity}.pem").is_file() and (out / f"{identity}.key").is_file():
            continue
        written.append(make_leaf(out, identity, ca, names)[0])
    return written


def configure(parser: argparse.ArgumentParser) -> None:
    common.add_config_argument(parser)
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="where to write (default: [bus.tls] certificates, else certs/ beside fleet.toml)")
    parser.add_argument("--host", action="append", default=[], metavar="NAME",
                        help="another DNS name or IP of the hub for its certificate (repeatable)")
    parser.add_argument("--add", action="append", default=[], metavar="IDENTITY",
                        help="an extra identity, e.g. detector-d3 or robot-r9 (repeatable)")
    parser.add_argument("--force", action="store_true", help="replace existing certificates and the CA")


def run(args: argparse.Namespace) -> int:
    conf = config.load(args.config, check_files=False)  # the certificates it names are what we make
    tls = conf.bus.tls
    out = Path(args.out) if args.out else Path(tls.certificates) if tls and tls.certificates else conf.path("certs")
    for identity in args.add:
        roles.check_identity(identity, "--add")
    written = make_all(conf, out, hosts=args.host, extra=args.add, force=args.force)
    for p in written:
        print(f"wrote {p}")
    kept = sorted({p.stem for p in out.glob("*.pem")} - {p.stem for p in written})
    if kept:
        print(f"kept existing: {', '.join(kept)}")
    print(f"CA: {out / 'ca.pem'} (keep {out / 'ca.key'} on one trusted machine only); copy to each host its own "
          "<identity>.pem/.key and ca.pem", file=sys.stderr)
    if os.name == "posix":
        os.chmod(out, 0o700)
    return 0
