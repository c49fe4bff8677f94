"""The one Zenoh session builder: how a member joins in each bus mode, the error when it cannot, and a
router on a port the system picks that reports the port it bound."""

from __future__ import annotations

import json
import threading

import pytest

from fleet import bus
from fleet.config import BusConf

HUB = "tcp/127.0.0.1:7447"


def cfg(c, key: str):
    return json.loads(c.get_json(key))


@pytest.mark.parametrize("conf, overrides, mode, connect, listen", [
    # a fleet with a router: members are its clients, at [bus] connect, else where it listens
    (BusConf(mode="router", listen=[HUB]), {}, "client", [HUB], None),
    (BusConf(mode="router", listen=[HUB, "tcp/127.0.0.1:0"]), {}, "client", [HUB], None),  # :0 is no target
    (BusConf(mode="router", listen=["tcp/0.0.0.0:7447"], connect=["tcp/10.0.0.10:7447"]), {}, "client",
     ["tcp/10.0.0.10:7447"], None),
    (BusConf(mode="router", listen=[HUB]), {"connect": ["tcp/10.0.0.9:7447"]}, "client", ["tcp/10.0.0.9:7447"],
     None),
    # --listen: a peer others can reach directly, still joining the router
    (BusConf(mode="router", listen=[HUB]), {"listen": ["tcp/0.0.0.0:7500"]}, "peer", [HUB], ["tcp/0.0.0.0:7500"]),
    (BusConf(mode="client", connect=["tcp/10.0.0.10:7447"]), {}, "client", ["tcp/10.0.0.10:7447"], None),
    # peers: a listen endpoint of their own (never [bus] listen: two members on one host would collide)
    (BusConf(mode="peer", listen=[HUB]), {}, "peer", [HUB], ["tcp/127.0.0.1:0"]),
    (BusConf(mode="peer", connect=["tcp/10.0.0.10:7447"]), {"listen": ["tcp/0.0.0.0:7501"]}, "peer",
     ["tcp/10.0.0.10:7447"], ["tcp/0.0.0.0:7501"]),
])
def test_member_config_in_every_mode(conf, overrides, mode, connect, listen):
    c = bus.member_config(conf, **overrides)
    assert cfg(c, "mode") == mode
    assert cfg(c, "connect/endpoints") == connect
    if listen is not None:
        assert cfg(c, "listen/endpoints") == listen


def test_tls_and_credentials_reach_every_member(tmp_path, monkeypatch):
    """Each member presents its own identity's certificate and user; the router gets the credentials file
    as its dictionary (a router given a user/password pair refuses everyone: issue 11)."""
    from fleet.config import TlsConf, UsrPwdConf

    for name in ("store.pem", "store.key", "hub.pem", "hub.key"):
        (tmp_path / name).write_text("x")
    creds = tmp_path / "users"
    creds.write_text("store:s3cret\nrobot-r1:other\n")
    conf = BusConf(mode="router", listen=["tls/127.0.0.1:7447"], identity="store",
                   tls=TlsConf(root_ca_certificate="ca.pem", certificates=str(tmp_path), enable_mtls=True),
                   usrpwd=UsrPwdConf(credentials_file=str(creds)))
    c = bus.member_config(conf)
    tls = cfg(c, "transport/link/tls")
    assert tls["root_ca_certificate"] == "ca.pem" and tls["enable_mtls"] is True
    assert tls["connect_certificate"] == str(tmp_path / "store.pem")
    assert tls["connect_private_key"] == str(tmp_path / "store.key")
    auth = cfg(c, "transport/auth/usrpwd")
    assert (auth["user"], auth["password"]) == ("store", "s3cret")
    monkeypatch.setenv("FW_PW", "from-env")
    env_conf = BusConf(mode="router", listen=["tcp/127.0.0.1:7447"], identity="robot-r9",
                       usrpwd=UsrPwdConf(password_env="FW_PW"))
    assert cfg(bus.member_config(env_conf), "transport/auth/usrpwd")["password"] == "from-env"
    router = bus.zenoh_config(conf, mode="router", connect=[])
    assert cfg(router, "transport/auth/usrpwd")["dictionary_file"] == str(creds)
    assert cfg(router, "transport/auth/usrpwd")["user"] is None  # no pair: it made the router refuse all
    assert cfg(router, "transport/link/tls")["listen_certificate"] == str(tmp_path / "hub.pem")


def test_joining_where_nobody_listens_says_what_to_start(dead_endpoint):
    with pytest.raises(bus.BusError, match=r"cannot join the bus at tcp/127\.0\.0\.1:\d+ .*`fleetwatch up`"):
        bus.join(BusConf(mode="router", listen=[dead_endpoint]))


def test_a_router_on_port_0_reports_the_port_it_bound_and_members_join_it():
    with bus.open_router(BusConf(mode="router", listen=["tcp/127.0.0.1:0"])) as router:
        (endpoint,) = bus.bound_endpoints(router)
        assert endpoint.startswith("tcp/127.0.0.1:") and not endpoint.endswith(":0")
        got = threading.Event()
        sub = router.declare_subscriber("test/ping", lambda s: got.set())
        try:
            with bus.join(BusConf(mode="router", listen=[endpoint])) as member:
                member.put("test/ping", b"1")
                assert got.wait(10), "the member's put did not reach the router"
        finally:
            sub.undeclare()


def test_a_taken_port_is_a_bus_error(router):
    with pytest.raises(bus.BusError, match="cannot listen at"):
        bus.open_router(BusConf(mode="router", listen=[router.endpoint]))
