"""Roles on the bus: who each fleet process is, and what the hub's router lets each one do.

Every process joins the bus as one **identity** — the subject the router's access control matches, as a
certificate common name (mTLS, ``fleetwatch certs``) and/or a username (``[bus.usrpwd]``)::

    robot-{robot_id}     an agent (or a replay/bridge publishing as that robot)
    detector-{id}        a detector service (ids listed in ``[bus.acl] detectors``)
    store                the reference store (answers queries) and the recorder (records)
    monitor              the web monitor, ros2-out: read only
    hub                  the router itself (its server certificate; never a subject)

``access_control`` turns ``fleet.toml`` into the router's ``access_control`` section (Zenoh 1.x: rules by
key expression, message kind and flow; subjects; policies joining them), default **deny**. Ingress is what
a member sends into the router, egress what the router sends out to it, so reading a key takes two rules:
the subscriber declaration in, the data out — and no rule ever pairs a message kind with both flows, or a
reader could also write. A publisher also needs the subscriber declarations *out* on its own keys
(egress ``declare_subscriber``): a Zenoh 1.10 client sends a put only where it knows of a subscriber
(writer-side filtering). Measured without that rule (0.5 s after joining): 0 of 10 puts delivered, by a
declared publisher or ``session.put``, whether the subscriber came first or last; in the fleet a robot
delivered 0 of ~150 frames and a detector's 147 reports reached no monitor. ``session.get`` needs no such
rule (a detector's query reached a store queryable declared after the detector joined).
What each role may do (``P`` = ``fleet/@v1/{site}``):

=========  ==========================================================================================
robot r    put ``P/r/camera/*/image``, ``P/r/pose``; liveliness token ``P/r/alive``; (subscribers to those)
detector   read frames, poses, anomalies (hand-over); query the store; put ``P/*/anomalies/*``,
           ``P/*/stats`` (+ their subscribers); token ``P/detector/{own id}/alive``; read detector tokens
store      queryable + reply on ``P/store/*``; read frames, poses, anomalies, stats (recording); put
           ``P/store/status`` (its recorder's health)
monitor    read anomalies, poses, stats, ``P/store/status`` and the robots' liveliness
=========  ==========================================================================================

An identity not in the table (another CA's certificate cannot even connect; a certificate of our CA or a
user not listed here can) joins and can do nothing. Zenoh's router must see every message, so under ACL
members join as clients (``fleet.bus`` refuses ``--listen``: peer links would bypass the router).
"""

from __future__ import annotations

import re
from typing import Any

from fleet import keys
from fleet.conf import ConfigError
from fleet.config import FleetConfig

HUB = "hub"
STORE = "store"
MONITOR = "monitor"
_IDENTITY = re.compile(r"^(?:robot-|detector-)?[A-Za-z0-9_.\-]+$")


def robot(robot_id: str) -> str:
    return f"robot-{keys.check_chunk(robot_id, 'robot_id')}"


def detector(detector_id: str) -> str:
    return f"detector-{keys.check_chunk(detector_id, 'detector_id')}"


def check_identity(value: str, what: str) -> str:
    """An identity is a certificate common name, a username and a file name: one key chunk, no ``:``."""
    if not isinstance(value, str) or not _IDENTITY.match(value):
        raise ConfigError(f"{what} {value!r} is not a valid identity (letters, digits, '_', '-', '.')")
    return value


def identities(conf: FleetConfig) -> list[str]:
    """Every identity of the fleet in ``fleet.toml``: robots, the ACL's detectors, the store, the monitor."""
    return [*(robot(r.robot_id) for r in conf.robots), *(detector(d) for d in conf.bus.acl.detectors),
            STORE, MONITOR]


def _rule(rid: str, flow: str, messages: list[str], key_exprs: list[str]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": key_exprs}


def _reads(rid: str, key_exprs: list[str]) -> list[dict[str, Any]]:
    """Subscribe (declaration in) and receive (data out) on ``key_exprs``: two rules, one per flow."""
    return [_rule(f"{rid}-sub", "ingress", ["declare_subscriber"], key_exprs),
            _rule(f"{rid}-data", "egress", ["put"], key_exprs)]


def _rules(conf: FleetConfig) -> tuple[list[dict[str, Any]], dict[str, list[str]]]:
    """All rules, and for each identity the ids of the rules it gets."""
    site = conf.site
    frames, poses, anomalies, stats = (keys.all_images(site), keys.all_poses(site), keys.all_anomalies(site),
                                       keys.all_stats(site))
    store_keys = [keys.store_reference(site), keys.store_calibration(site)]
    rules = [
        *_reads("detector-read", [frames, poses, anomalies]),
        _rule("detector-query", "ingress", ["query"], store_keys),
        _rule("detector-replies", "egress", ["reply"], store_keys),
        _rule("detector-publish", "ingress", ["put"], [anomalies, stats]),
        _rule("detector-subscribers", "egress", ["declare_subscriber"], [anomalies, stats]),
        _rule("detector-members-sub", "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
              [keys.all_detectors_alive(site)]),
        _rule("detector-members-data", "egress", ["liveliness_token"], [keys.all_detectors_alive(site)]),
        _rule("store-serve", "ingress", ["declare_queryable", "reply"], store_keys),
        _rule("store-queries", "egress", ["query"], store_keys),
        # ``store record --robot R`` subscribes to ``P/R/**``: the declaration must be allowed as written
        # (Zenoh checks the declared expression itself); what reaches the store is still only the data rule's
        _rule("store-record-sub", "ingress", ["declare_subscriber"], [frames, poses, anomalies, stats,
                                                                      keys.all_robots_all(site)]),
        _rule("store-record-data", "egress", ["put"], [frames, poses, anomalies, stats]),
        _rule("store-status-publish", "ingress", ["put"], [keys.store_status(site)]),
        _rule("store-status-subscribers", "egress", ["declare_subscriber"], [keys.store_status(site)]),
        *_reads("monitor-read", [anomalies, poses, stats, keys.store_status(site)]),
        _rule("monitor-alive-sub", "ingress", ["declare_liveliness_subscriber", "liveliness_query"],
              [keys.all_robots_alive(site)]),
        _rule("monitor-alive-data", "egress", ["liveliness_token"], [keys.all_robots_alive(site)]),
    ]
    grants: dict[str, list[str]] = {
        STORE: ["store-serve", "store-queries", "store-record-sub", "store-record-data", "store-status-publish",
                "store-status-subscribers"],
        MONITOR: ["monitor-read-sub", "monitor-read-data", "monitor-alive-sub", "monitor-alive-data"],
    }
    for r in conf.robots:
        who = robot(r.robot_id)
        mine = [keys.robot_images(site, r.robot_id), keys.pose(site, r.robot_id)]
        rules += [_rule(f"{who}-publish", "ingress", ["put"], mine),
                  _rule(f"{who}-subscribers", "egress", ["declare_subscriber"], mine),
                  _rule(f"{who}-alive", "ingress", ["liveliness_token"], [keys.robot_alive(site, r.robot_id)])]
        grants[who] = [f"{who}-publish", f"{who}-subscribers", f"{who}-alive"]
    shared = ["detector-read-sub", "detector-read-data", "detector-query", "detector-replies", "detector-publish",
              "detector-subscribers", "detector-members-sub", "detector-members-data"]
    for d in conf.bus.acl.detectors:
        who = detector(d)
        rules.append(_rule(f"{who}-alive", "ingress", ["liveliness_token"], [keys.detector_alive(site, d)]))
        grants[who] = [*shared, f"{who}-alive"]
    return rules, grants


def access_control(conf: FleetConfig) -> dict[str, Any]:
    """The hub router's ``access_control`` config from ``fleet.toml`` (default deny; one subject per
    identity: its certificate common name under mTLS, its username under usrpwd, both when both are on)."""
    mtls = conf.bus.tls is not None and conf.bus.tls.enable_mtls
    if not mtls and conf.bus.usrpwd is None:
        raise ConfigError("bus.acl.enabled needs bus.tls.enable_mtls = true or [bus.usrpwd]: without them the "
                          "router cannot tell one member from another")
    rules, grants = _rules(conf)
    subjects, policies = [], []
    for who, granted in grants.items():
        subject: dict[str, Any] = {"id": who}
        if mtls:
            subject["cert_common_names"] = [who]
        if conf.bus.usrpwd is not None:
            subject["usernames"] = [who]
        subjects.append(subject)
        policies.append({"id": f"{who}-policy", "subjects": [who], "rules": granted})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def describe(conf: FleetConfig) -> str:
    """One line for ``fleetwatch up``: is the bus open, and if not what protects it."""
    b = conf.bus
    mtls = b.tls is not None and b.tls.enable_mtls
    how = [x for x, on in (("mTLS", mtls), ("TLS", b.tls is not None and not mtls),
                           ("user/password", b.usrpwd is not None)) if on]
    if not how and not b.acl.enabled:
        return ("bus: OPEN — no authentication, no access control: any process that reaches "
                f"{', '.join(b.listen)} can read and publish everything (fine on loopback; see docs/security.md)")
    auth = ", ".join(how) if how else "no authentication"
    if not b.acl.enabled:
        return f"bus: {auth}; no access control — every authenticated member may read and publish everything"
    _, grants = _rules(conf)
    roles = ", ".join(grants)
    return f"bus: {auth}; access control enforced by the router (default deny) for {len(grants)} identities: {roles}"


def as_member(conf: FleetConfig, identity: str) -> FleetConfig:
    """``conf`` for a process that joins the bus as ``identity`` (its certificate, its username)."""
    import msgspec

    check_identity(identity, "bus identity")
    return msgspec.structs.replace(conf, bus=msgspec.structs.replace(conf.bus, identity=identity))


def check_files(conf: FleetConfig, members: list[str]) -> None:
    """Everything the hub's router and the ``members`` will need to join — their certificates, passwords,
    TLS on every endpoint under mTLS — checked now, by building their security settings: a missing one is
    a ``ConfigError`` naming it before anything slow starts, not a join failure minutes later."""
    from fleet import bus

    bus.security_config(conf.bus, router=True, endpoints=list(conf.bus.listen))
    for who in members:
        bus.security_config(as_member(conf, who).bus, router=False, endpoints=bus.join_endpoints(conf.bus))
