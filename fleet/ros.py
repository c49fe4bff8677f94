"""The rmw_zenoh contract: how a ROS 2 topic looks on a Zenoh bus (keys, attachment, type hashes,
liveliness tokens), so fleetwatch reads ROS 2 robots and ROS 2 nodes read fleetwatch with no bridge.

Format followed: ``ros2/rmw_zenoh`` ``docs/design.md`` (repository commit 2feea92b), i.e. rmw_zenoh_cpp 0.2.4
and later on Jazzy — 0.2.4 changed the attachment to zenoh-ext serialization (#605); the newest release
in its changelog is 0.2.5 (2025-06-18). In short:

- **data key**: ``<domain_id>/<fully qualified topic without the leading />/<DDS type name>/<type hash>``,
  e.g. ``0/chatter/std_msgs::msg::dds_::String_/RIHS01_df668c74…``; payload = CDR with its 4-byte
  encapsulation header (what ``rosbags``' ``serialize_cdr`` writes).
- **attachment** of every put: zenoh-ext serialization of (int64 sequence number, int64 source
  timestamp in ns since the epoch, 16-byte publisher GID) = 8 B LE + 8 B LE + 1 B length (16) + 16 B.
- **type hash**: REP-2016 ``RIHS01_<sha256>`` of the type description, computed by ``rosbags``
  (``Typestore.hash_rihs01``) from the message definitions of ROS 2 Jazzy; ``vision_msgs`` (not a core
  package, absent from rosbags' stores) is registered from its field definitions (vision_msgs 4.x).
- **liveliness** (graph discovery: ``ros2 topic list``): ``@ros2_lv/<domain>/<zid>/<node_id>/<entity_id>/
  <kind>/<enclave>/<namespace>/<node>[/<topic>/<type>/<hash>/<qos>]``, names mangled ``/`` → ``%``.

**zenoh-bridge-ros2dds** (a DDS robot bridged onto Zenoh) uses a simpler layout, also here: data on
``<bridge namespace>/<topic>`` (no leading ``/``, no type, no attachment), CDR payloads, and one liveliness
token per routed publisher, ``@ros2_lv/<zenoh id>/MP/<key, / → §>/<ROS type, / → §>/<qos>`` — where the
type of a topic is learnt (format of eclipse-zenoh/zenoh-plugin-ros2dds ``liveliness_mgt.rs``).

Why a module in ``fleet/``: the agent (ROS 2 robots in) and the monitor side (anomalies out) both speak
it; like ``fleet/keys.py``, nobody writes an rmw_zenoh key by hand. ``is_bag`` is here too: the agents
read bags (``agents.rosbag``) and the store refuses one given as a clean run, and neither imports the other.
"""

from __future__ import annotations

import functools
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

DEFAULT_DOMAIN = 0
ADMIN_SPACE = "@ros2_lv"
GID_SIZE = 16
# rmw_zenoh's compact QoS of a liveliness token: empty fields are the default profile (reliable,
# volatile, keep last), here with depth 10 — the form of the design document's examples
DEFAULT_QOS = "::,10:,:,:,,"
ENTITY_KINDS = ("NN", "MP", "MS", "SS", "SC")

# vision_msgs 4.x (ROS 2) field definitions: what the RIHS01 hash of Detection2DArray is computed from
VISION_MSGS: dict[str, str] = {
    "vision_msgs/msg/Point2D": "float64 x\nfloat64 y\n",
    "vision_msgs/msg/Pose2D": "vision_msgs/Point2D position\nfloat64 theta\n",
    "vision_msgs/msg/BoundingBox2D": "vision_msgs/Pose2D center\nfloat64 size_x\nfloat64 size_y\n",
    "vision_msgs/msg/ObjectHypothesis": "string class_id\nfloat64 score\n",
    "vision_msgs/msg/ObjectHypothesisWithPose": "vision_msgs/ObjectHypothesis hypothesis\n"
                                                "geometry_msgs/PoseWithCovariance pose\n",
    "vision_msgs/msg/Detection2D": "std_msgs/Header header\nvision_msgs/ObjectHypothesisWithPose[] results\n"
                                   "vision_msgs/BoundingBox2D bbox\nstring id\n",
    "vision_msgs/msg/Detection2DArray": "std_msgs/Header header\nvision_msgs/Detection2D[] detections\n",
}

_NAME_CHUNK = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_MSGTYPE = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)/msg/([A-Za-z_][A-Za-z0-9_]*)$")
_DDS = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)::msg::dds_::([A-Za-z_][A-Za-z0-9_]*)_$")


class RosContractError(ValueError):
    """A topic name, type or key that does not follow the ROS 2 / rmw_zenoh rules; the message says which."""


# --- names and keys --------------------------------------------------------------------------------------
def check_topic(topic: str) -> str:
    """A fully qualified ROS 2 topic name (``/a/b``), returned without its trailing slash."""
    t = str(topic)
    chunks = t.strip("/").split("/")
    if not t.startswith("/") or not t.strip("/") or not all(_NAME_CHUNK.match(c) for c in chunks):
        raise RosContractError(f"topic {topic!r}: expected a fully qualified ROS 2 name such as /front/image_raw "
                               "(chunks of letters, digits and _, not starting with a digit)")
    return "/" + "/".join(chunks)


def ros_name(text: str) -> str:
    """``text`` as one valid ROS 2 name chunk: other characters become ``_``; a leading digit gets ``_``."""
    s = re.sub(r"[^A-Za-z0-9_]", "_", str(text)) or "_"
    return "_" + s if s[0].isdigit() else s


def dds_type(msgtype: str) -> str:
    """``sensor_msgs/msg/Image`` → ``sensor_msgs::msg::dds_::Image_`` (the type name in the key)."""
    m = _MSGTYPE.match(msgtype)
    if not m:
        raise RosContractError(f"message type {msgtype!r}: expected PACKAGE/msg/NAME")
    return f"{m.group(1)}::msg::dds_::{m.group(2)}_"


def ros_type(dds: str) -> str:
    """``sensor_msgs::msg::dds_::Image_`` → ``sensor_msgs/msg/Image``."""
    m = _DDS.match(dds)
    if not m:
        raise RosContractError(f"DDS type name {dds!r}: expected PACKAGE::msg::dds_::NAME_")
    return f"{m.group(1)}/msg/{m.group(2)}"


def domain_id(value: int | str | None = None) -> int:
    """The ROS domain: ``value``, else ``ROS_DOMAIN_ID``, else 0."""
    v = value if value is not None else os.environ.get("ROS_DOMAIN_ID", DEFAULT_DOMAIN)
    try:
        d = int(v)
    except (TypeError, ValueError):
        raise RosContractError(f"ROS domain id {v!r}: expected an integer 0..232") from None
    if not 0 <= d <= 232:
        raise RosContractError(f"ROS domain id {d}: expected 0..232")
    return d


def topic_key(domain: int, topic: str, msgtype: str, type_hash: str | None = None) -> str:
    """The data key of ``topic`` with type ``msgtype`` (hash computed when not given)."""
    return f"{domain}/{check_topic(topic).lstrip('/')}/{dds_type(msgtype)}/{type_hash or rihs01(msgtype)}"


def topic_selector(domain: int, topic: str) -> str:
    """Every type and hash of ``topic``: the type is read from each sample's key (``parse_topic_key``)."""
    return f"{domain}/{check_topic(topic).lstrip('/')}/*/*"


@dataclass(frozen=True)
class TopicKey:
    domain: int
    topic: str
    msgtype: str
    type_hash: str


def parse_topic_key(key: str) -> TopicKey:
    """A data key back into (domain, topic, type, hash); ``RosContractError`` when it is not one."""
    parts = str(key).split("/")
    if len(parts) < 4 or not parts[0].isdigit():
        raise RosContractError(f"key {key!r}: expected <domain>/<topic>/<dds type>/<type hash>")
    return TopicKey(int(parts[0]), check_topic("/" + "/".join(parts[1:-2])), ros_type(parts[-2]), parts[-1])


# --- attachment ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Attachment:
    """rmw_zenoh's per-message metadata: sequence number, source timestamp (ns), publisher GID."""

    seq: int
    stamp_ns: int
    gid: bytes


def encode_attachment(seq: int, stamp_ns: int, gid: bytes) -> bytes:
    """The attachment bytes (zenoh-ext serialization, as rmw_zenoh_cpp's ``AttachmentData``)."""
    from zenoh import ext

    if len(gid) != GID_SIZE:
        raise RosContractError(f"publisher GID of {len(gid)} bytes; rmw_zenoh uses {GID_SIZE}")
    return ext.z_serialize((ext.Int64(int(seq)), ext.Int64(int(stamp_ns)), bytes(gid))).to_bytes()


def decode_attachment(data: bytes | None) -> Attachment | None:
    """The attachment of a received sample, or None when it is missing or malformed (never raises)."""
    if not data:
        return None
    from zenoh import ZBytes, ext

    try:
        seq, stamp, gid = ext.z_deserialize(tuple[ext.Int64, ext.Int64, bytes], ZBytes(bytes(data)))
    except Exception:  # ZDeserializeError, or a payload of another shape
        return None
    if len(gid) != GID_SIZE:
        return None
    return Attachment(int(seq), int(stamp), bytes(gid))


def new_gid() -> bytes:
    """A random 16-byte publisher GID (rmw_zenoh derives its own from the session and entity ids)."""
    return os.urandom(GID_SIZE)


# --- liveliness ------------------------------------------------------------------------------------------
def mangle(name: str) -> str:
    """A ROS name as one key chunk: ``/`` → ``%``; empty → ``%``."""
    return name.replace("/", "%") if name else "%"


def node_token(domain: int, zid: str, node_id: int, node: str, namespace: str = "") -> str:
    """The liveliness token of a node (kind ``NN``)."""
    return f"{ADMIN_SPACE}/{domain}/{zid}/{node_id}/{node_id}/NN/%/{mangle(namespace)}/{ros_name(node)}"


def entity_token(domain: int, zid: str, node_id: int, entity_id: int, kind: str, node: str, topic: str,
                 msgtype: str, type_hash: str | None = None, qos: str = DEFAULT_QOS, namespace: str = "") -> str:
    """The liveliness token of a publisher (``MP``) or subscription (``MS``) of ``node`` on ``topic``."""
    if kind not in ENTITY_KINDS[1:]:
        raise RosContractError(f"entity kind {kind!r}: expected one of {', '.join(ENTITY_KINDS[1:])}")
    return (f"{ADMIN_SPACE}/{domain}/{zid}/{node_id}/{entity_id}/{kind}/%/{mangle(namespace)}/{ros_name(node)}/"
            f"{mangle(check_topic(topic))}/{dds_type(msgtype)}/{type_hash or rihs01(msgtype)}/{qos}")


# --- zenoh-bridge-ros2dds ------------------------------------------------------------------------------
BRIDGE_PUBLISHERS = "@ros2_lv/*/MP/**"  # every publisher routed by any bridge
_BRIDGE_SLASH = "§"


def bridge_key(topic: str) -> str:
    """The Zenoh key a bridge routes ``topic`` on (include the bridge's namespace in ``topic``)."""
    return check_topic(topic).lstrip("/")


def bridge_token(zid: str, topic: str, msgtype: str, qos: str = ":::") -> str:
    """A bridge's liveliness token for a routed publisher (what ``parse_bridge_token`` reads)."""
    return (f"{ADMIN_SPACE}/{zid}/MP/{bridge_key(topic).replace('/', _BRIDGE_SLASH)}/"
            f"{msgtype.replace('/', _BRIDGE_SLASH)}/{qos}")


def parse_bridge_token(key: str) -> tuple[str, str] | None:
    """(topic, ROS type) of a bridge publisher token; None for any other key (an rmw_zenoh token)."""
    parts = str(key).split("/")
    if len(parts) != 6 or parts[0] != ADMIN_SPACE or parts[2] != "MP":
        return None
    topic, msgtype = "/" + parts[3].replace(_BRIDGE_SLASH, "/"), parts[4].replace(_BRIDGE_SLASH, "/")
    if not _MSGTYPE.match(msgtype):
        return None
    try:
        return check_topic(topic), msgtype
    except RosContractError:
        return None


# --- types and CDR ---------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=1)
def typestore() -> Any:
    """rosbags' ROS 2 Jazzy typestore with ``vision_msgs`` registered (CDR and RIHS01 for every type here)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    for name, text in VISION_MSGS.items():
        ts.register(get_types_from_msg(text, name))
    return ts


def rihs01(msgtype: str) -> str:
    """The REP-2016 type hash ``RIHS01_…`` of ``msgtype``."""
    ts = typestore()
    if msgtype not in ts.types:
        raise RosContractError(f"message type {msgtype!r} is not known to fleetwatch's ROS 2 typestore")
    return ts.hash_rihs01(msgtype)


def serialize(msg: Any, msgtype: str) -> bytes:
    return bytes(typestore().serialize_cdr(msg, msgtype))


def deserialize(data: bytes, msgtype: str) -> Any:
    """CDR bytes → message object (``RosContractError`` for an unknown type, rosbags' error for bad data)."""
    ts = typestore()
    if msgtype not in ts.types:
        raise RosContractError(f"message type {msgtype!r} is not known to fleetwatch's ROS 2 typestore")
    return ts.deserialize_cdr(data, msgtype)


# --- bag files -------------------------------------------------------------------------------------------
def is_bag(path: str | Path) -> bool:
    """A ROS bag: a ROS 2 bag directory (``metadata.yaml``), a ``.bag`` / ``.db3`` file, or an ``.mcap``
    file written by ROS 2 (MCAP profile ``ros2``; fleetwatch's own recordings have profile ``fleetwatch``)."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    if p.suffix in (".bag", ".db3"):
        return True
    return p.suffix == ".mcap" and p.is_file() and mcap_profile(p) == "ros2"


def mcap_profile(path: Path) -> str | None:
    """The profile in an MCAP file's header (``ros2``, ``fleetwatch``), None when it is not an MCAP file."""
    from mcap.records import Header
    from mcap.stream_reader import StreamReader

    try:
        with path.open("rb") as f:
            first = next(iter(StreamReader(f).records), None)
    except Exception:  # not an MCAP at all: the caller's reader will say why
        return None
    return first.profile if isinstance(first, Header) else None
