"""The one Zenoh session builder (zenoh-python examples style: ``with``, nothing global).

Every fleetwatch process joins the bus through ``join`` (agents, detectors, the store, the monitor, the
recorder, replay) and the hub's router opens through ``open_router``; both build their ``zenoh.Config``
with ``zenoh_config``. So peer mode, TLS, credentials and the error for an unreachable router are decided
here, once.

How a member joins (``member_config``), from the ``[bus]`` section and the per-process ``--connect`` /
``--listen`` overrides:

- it joins at ``connect`` (``--connect``), else ``[bus] connect``, else ``[bus] listen`` — where the fleet's
  router (the hub's ``fleetwatch up``) listens;
- ``mode = "router"`` or ``"client"``: the member is a *client* of those endpoints (it fails at once when
  nobody listens there: a ``BusError`` that says what to start); with ``--listen`` it is a *peer* that
  also listens there, so others can reach it directly;
- ``mode = "peer"``: the member is a peer that connects to those endpoints and listens at ``--listen``,
  else at ``tcp/127.0.0.1:0`` — a peer must listen on something or it exchanges nothing (NOTES), and a
  port of its own means several members on one host never fight over ``[bus] listen``.

Pitfalls this module exists to avoid (see NOTES): never fork after a session opened (use the ``spawn``
start method), always close sessions (``with bus.join(...) as s``) or the interpreter hangs at exit.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fleet.conf import ConfigError
from fleet.config import BusConf, UsrPwdConf
from fleet.roles import HUB

if TYPE_CHECKING:
    import zenoh

MSGPACK = "application/msgpack"
EPHEMERAL = "tcp/127.0.0.1:0"


class BusError(ConfigError):
    """This process cannot join the bus (nobody listens where it connects, bad TLS files, a port taken)."""


def zenoh_config(bus: BusConf, *, mode: str | None = None, listen: Sequence[str] | None = None,
                 connect: Sequence[str] | None = None, access_control: dict[str, Any] | None = None) -> zenoh.Config:
    """A ``zenoh.Config`` from the ``[bus]`` section, with per-process overrides of mode and endpoints.

    A peer with nothing to listen on reaches a router but exchanges nothing, so peers without an explicit
    ``listen`` get ``tcp/127.0.0.1:0``. A router listening on a ``:0`` port gets a read-only admin space:
    Zenoh reports the port the system chose only there (``bound_endpoints``). ``access_control`` (a router's:
    ``fleet.roles.access_control``) goes in as it is. TLS files and credentials are those of
    ``bus.identity`` (``security_config``).
    """
    import zenoh

    mode = mode or bus.mode
    listen = list(bus.listen if listen is None else listen)
    connect = list(bus.connect if connect is None else connect)
    if mode == "peer" and not listen:
        listen = [EPHEMERAL]
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(bus.multicast_scouting)))
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(connect))
    if mode == "router" and any(_ephemeral(e) for e in listen):
        c.insert_json5("adminspace/enabled", "true")
        c.insert_json5("adminspace/permissions", json.dumps({"read": True, "write": False}))
    for key, value in security_config(bus, router=mode == "router" and not connect, endpoints=listen + connect).items():
        c.insert_json5(key, json.dumps(value))
    if access_control is not None:
        c.insert_json5("access_control", json.dumps(access_control))
    return c


def security_config(bus: BusConf, *, router: bool, endpoints: Sequence[str] = ()) -> dict[str, Any]:
    """The TLS and usrpwd sections (Zenoh config paths → values) for ``bus.identity``, or for the hub's
    router (``router``). Why each rule (all measured with eclipse-zenoh 1.10, see docs/security.md):

    - a folder ``[bus.tls] certificates`` gives every identity its own ``<identity>.pem/.key`` (the
      router: ``hub``), so the router's ACL can tell members apart by certificate common name; explicit
      ``*_certificate`` settings win (a host with one certificate);
    - Zenoh's router authenticates users only from a ``dictionary_file``: given a ``user``/``password``
      pair instead it refuses every client, its own fleet's included (issue 11). So the router gets the
      ``credentials_file`` as its dictionary, and a member its identity as user with the password from
      ``password_env`` or from its line of that file.
    """
    out: dict[str, Any] = {}
    who = HUB if router else bus.identity
    tls = bus.tls
    if tls is not None:
        if tls.enable_mtls:
            plain = [e for e in endpoints if not e.startswith("tls/")]
            if plain:
                raise BusError(f"bus.tls.enable_mtls is on but {plain} is not a tls/ endpoint: a client would "
                               "join there without a certificate")
        files = {k: getattr(tls, k) for k in ("root_ca_certificate", "listen_certificate", "listen_private_key",
                                              "connect_certificate", "connect_private_key")}
        if tls.certificates:
            if not who:
                raise BusError("bus.tls.certificates is set but this process has no bus identity (robot-<id>, "
                               "detector-<id>, store, monitor) to pick its certificate by")
            cert, key = identity_files(tls.certificates, who)
            for side in ("listen", "connect"):
                if files[f"{side}_certificate"] is None:
                    files[f"{side}_certificate"], files[f"{side}_private_key"] = cert, key
        t: dict[str, Any] = {k: v for k, v in files.items() if v}
        if tls.enable_mtls:
            t["enable_mtls"] = True
        out["transport/link/tls"] = t
    up = bus.usrpwd
    if up is not None:
        if router:
            if up.credentials_file is None:
                raise BusError("the hub's router needs bus.usrpwd.credentials_file (user:password lines): it "
                               "accepts exactly the users listed there")
            out["transport/auth/usrpwd"] = {"dictionary_file": up.credentials_file}
        else:
            if not who:
                raise BusError("[bus.usrpwd] is set but this process has no bus identity to log in as")
            out["transport/auth/usrpwd"] = {"user": who, "password": password_of(up, who)}
    return out


def identity_files(folder: str, identity: str) -> tuple[str, str]:
    """``<folder>/<identity>.pem`` and ``.key``; a ``BusError`` naming the missing file and the command
    that makes it (checked before joining: Zenoh's own error for a missing file names no setting)."""
    cert, key = Path(folder) / f"{identity}.pem", Path(folder) / f"{identity}.key"
    for p in (cert, key):
        if not p.is_file():
            how = "" if identity == HUB else f"; `--add {identity}` for one outside fleet.toml"
            raise BusError(f"bus.tls.certificates: no {p.name} for identity {identity!r} in {folder} "
                           f"(`fleetwatch certs` makes the hub's and one per identity of fleet.toml{how})")
    return str(cert), str(key)


def password_of(up: UsrPwdConf, user: str) -> str:
    """This member's password: ``$password_env`` if set, else its ``user:password`` line of the
    credentials file. Errors name the variable or the file, never the secret."""
    if up.password_env:
        pw = os.environ.get(up.password_env)
        if pw:
            return pw
        if up.credentials_file is None:
            raise BusError(f"bus.usrpwd.password_env: the environment variable {up.password_env} is not set "
                           f"(it holds the password of {user!r})")
    path = up.credentials_file
    if path is None:
        raise BusError("[bus.usrpwd] names neither credentials_file nor password_env: no password for "
                       f"{user!r}")
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as e:
        raise BusError(f"bus.usrpwd.credentials_file: cannot read {path} ({e.strerror})") from e
    for line in lines:
        name, sep, pw = line.partition(":")
        if sep and name == user and pw:
            return pw
    raise BusError(f"bus.usrpwd.credentials_file: {path} has no 'user:password' line for {user!r}")


def _ephemeral(endpoint: str) -> bool:
    return endpoint.rsplit("#", 1)[0].endswith(":0")


def join_endpoints(bus: BusConf, connect: Sequence[str] | None = None) -> list[str]:
    """Where a member joins: ``connect``, else ``[bus] connect``, else ``[bus] listen`` (``:0`` ports excluded)."""
    if connect:
        return list(connect)
    return list(bus.connect) or [e for e in bus.listen if not _ephemeral(e)]


def member_config(bus: BusConf, *, connect: Sequence[str] | None = None,
                  listen: Sequence[str] | None = None) -> zenoh.Config:
    """How a fleet process joins the bus (the rules are in the module docstring)."""
    endpoints = join_endpoints(bus, connect)
    if bus.acl.enabled and listen:
        raise BusError(f"--listen {', '.join(listen)}: under [bus.acl] every member joins as a client of the "
                       "router, so that every message passes its access control (a listening peer would not)")
    if bus.mode == "peer":
        return zenoh_config(bus, mode="peer", listen=list(listen or [EPHEMERAL]), connect=endpoints)
    if listen:
        return zenoh_config(bus, mode="peer", listen=list(listen), connect=endpoints)
    return zenoh_config(bus, mode="client", listen=[], connect=endpoints)


def client_of(bus: BusConf) -> zenoh.Config:
    """Config of a client of the bus's router(s): ``member_config`` of a router or client fleet."""
    return zenoh_config(bus, mode="client", listen=[], connect=join_endpoints(bus))


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """Open a session from a ready config; use it as a context manager so it is always closed."""
    import zenoh

    return zenoh.open(conf)


def join(bus: BusConf, *, connect: Sequence[str] | None = None,
         listen: Sequence[str] | None = None) -> zenoh.Session:
    """Join the bus as a fleet member; ``BusError`` (saying what to start) when that is not possible."""
    conf = member_config(bus, connect=connect, listen=listen)
    try:
        return open_session(conf)
    except Exception as e:  # zenoh raises ZError, whose import path is not stable across releases
        where = ", ".join(join_endpoints(bus, connect)) or "(no endpoint configured)"
        secured = bus.tls is not None or bus.usrpwd is not None
        hint = (f" — or it refused {bus.identity or 'this member'}'s certificate or credentials" if secured else "")
        raise BusError(f"cannot join the bus at {where} ({e}); is the router running? "
                       f"`fleetwatch up` starts one{hint}") from e


@contextlib.contextmanager
def joined(bus: BusConf, session: zenoh.Session | None = None, *, connect: Sequence[str] | None = None,
           listen: Sequence[str] | None = None) -> Iterator[zenoh.Session]:
    """``with bus.joined(conf.bus, session, connect=..., listen=...) as s``: a given session as is (the
    caller closes it), else ``join`` — closed when the block ends."""
    if session is not None:
        yield session
        return
    with join(bus, connect=connect, listen=listen) as s:
        yield s


def open_router(bus: BusConf, *, listen: Sequence[str] | None = None,
                access_control: dict[str, Any] | None = None) -> zenoh.Session:
    """Open a router-mode session listening at ``listen`` (default ``[bus] listen``); it connects nowhere:
    ``[bus] connect`` is where the *members* join it. ``access_control``: the roles it enforces
    (``fleet.roles.access_control``). ``BusError`` when a port is taken."""
    endpoints = list(bus.listen if listen is None else listen)
    conf = zenoh_config(bus, mode="router", listen=endpoints, connect=[], access_control=access_control)
    try:
        return open_session(conf)
    except Exception as e:  # ZError: see ``join``
        raise BusError(f"cannot listen at {', '.join(endpoints) or '(nothing)'} ({e}); is another router "
                       "running there? choose another [bus] listen endpoint") from e


def bound_endpoints(router: zenoh.Session, timeout: float = 5.0) -> list[str]:
    """The endpoints a router session really listens on (a ``:0`` port resolved to the one the system
    bound), read from its admin space. The router must listen on a ``:0`` port (``zenoh_config``)."""
    zid = str(router.info.zid())
    for reply in router.get(f"@/{zid}/router", timeout=timeout):
        if reply.ok is not None:
            locators = json.loads(reply.ok.payload.to_bytes()).get("locators") or []
            return [str(x) for x in locators]
    raise BusError("the router did not report its endpoints (admin space off: no :0 listen endpoint?)")
