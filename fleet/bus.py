"""The one Zenoh config builder and session opener (zenoh-python examples style: ``with``, nothing global).

Pitfalls this module exists to avoid (see NOTES): never fork after ``zenoh.open`` (use the ``spawn``
start method), always close sessions (``with bus.open_session(...) as s``) or the interpreter hangs at
exit, and give peers a listen endpoint or they exchange nothing.
"""

from __future__ import annotations

import json
import socket
from collections.abc import Sequence

import zenoh

from fleet.config import BusConf

MSGPACK = "application/msgpack"


def zenoh_config(bus: BusConf, *, mode: str | None = None, listen: Sequence[str] | None = None,
                 connect: Sequence[str] | None = None) -> zenoh.Config:
    """Build a ``zenoh.Config`` from the ``[bus]`` section, with per-process overrides.

    A peer with nothing to listen on reaches a router but exchanges nothing, so peers without an explicit
    ``listen`` get ``tcp/127.0.0.1:0``.
    """
    mode = mode or bus.mode
    listen = list(bus.listen if listen is None else listen)
    connect = list(bus.connect if connect is None else connect)
    if mode == "peer" and not listen:
        listen = ["tcp/127.0.0.1:0"]
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(bus.multicast_scouting)))
    if listen:
        c.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps(connect))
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


def client_of(bus: BusConf) -> zenoh.Config:
    """Config for a process that joins the bus through the router(s) of ``bus`` (its listen endpoints)."""
    endpoints = list(bus.connect) or [e for e in bus.listen if not e.endswith(":0")]
    return zenoh_config(bus, mode="client", listen=[], connect=endpoints)


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """Open a session; use it as a context manager so it is always closed."""
    return zenoh.open(conf)


def free_port() -> int:
    """A free TCP port on loopback (zenoh does not report the real port of a ``:0`` listener)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
