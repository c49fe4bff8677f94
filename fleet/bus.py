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
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING

from fleet.conf import ConfigError
from fleet.config import BusConf

if TYPE_CHECKING:
    import zenoh

MSGPACK = "application/msgpack"
EPHEMERAL = "tcp/127.0.0.1:0"


class BusError(ConfigError):
    """This process cannot join the bus (nobody listens where it connects, bad TLS files, a port taken)."""


def zenoh_config(bus: BusConf, *, mode: str | None = None, listen: Sequence[str] | None = None,
                 connect: Sequence[str] | None = None) -> zenoh.Config:
    """A ``zenoh.Config`` from the ``[bus]`` section, with per-process overrides of mode and endpoints.

    A peer with nothing to listen on reaches a router but exchanges nothing, so peers without an explicit
    ``listen`` get ``tcp/127.0.0.1:0``. A router listening on a ``:0`` port gets a read-only admin space:
    Zenoh reports the port the system chose only there (``bound_endpoints``).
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
    if bus.tls is not None:
        tls = {k: v for k, v in {
            "root_ca_certificate": bus.tls.root_ca_certificate,
            "listen_certificate": bus.tls.listen_certificate,
            "listen_private_key": bus.tls.listen_private_key,
            "connect_certificate": bus.tls.connect_certificate,
            "connect_private_key": bus.tls.connect_private_key,
        }.items() if v}
        if bus.tls.enable_mtls:
            tls["enable_mtls"] = True
        c.insert_json5("transport/link/tls", json.dumps(tls))
    if bus.user and bus.password:
        c.insert_json5("transport/auth/usrpwd", json.dumps({"user": bus.user, "password": bus.password}))
    return c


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
    try:
        return open_session(member_config(bus, connect=connect, listen=listen))
    except Exception as e:  # zenoh raises ZError, whose import path is not stable across releases
        where = ", ".join(join_endpoints(bus, connect)) or "(no endpoint configured)"
        raise BusError(f"cannot join the bus at {where} ({e}); is the router running? "
                       "`fleetwatch up` starts one") from e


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


def open_router(bus: BusConf, *, listen: Sequence[str] | None = None) -> zenoh.Session:
    """Open a router-mode session listening at ``listen`` (default ``[bus] listen``); it connects nowhere:
    ``[bus] connect`` is where the *members* join it. ``BusError`` when a port is taken."""
    endpoints = list(bus.listen if listen is None else listen)
    try:
        return open_session(zenoh_config(bus, mode="router", listen=endpoints, connect=[]))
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
