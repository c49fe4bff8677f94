"""The Zenoh key space: the only place a key expression is written.

Layout (``{site}``, ``{robot_id}``, ``{camera}`` are single chunks: no ``/``, ``*``, ``$``, ``#``, ``?``)::

    fleet/@v1/{site}/{robot_id}/camera/{camera}/image     Frame        agent → detector, store
    fleet/@v1/{site}/{robot_id}/pose                      PoseMsg      agent → detector, store, monitor
    fleet/@v1/{site}/{robot_id}/anomalies/{camera}        AnomalyReport detector → store, monitor
    fleet/@v1/{site}/{robot_id}/stats                     Stats        detector → monitor
    fleet/@v1/{site}/{robot_id}/alive                     liveliness token of the robot's agent
    fleet/@v1/{site}/detector/{detector_id}/alive         liveliness token of a detector (scale-out)
    fleet/@v1/{site}/store/reference                      queryable: ReferenceQuery → ReferenceReply
    fleet/@v1/{site}/store/calibration                    queryable: camera → Calibration

Why: the robot id sits before the subject so that one subscription ``fleet/@v1/{site}/{robot_id}/**``
takes everything a robot sends (what a detector serving that robot needs); the subject sits before the
camera so that ``.../anomalies/*`` takes all cameras. ``@v1`` is a verbatim chunk that ``*`` never
matches (Zenoh's verbatim rule), so a future ``@v2`` fleet on the same routers is never mixed in.
"""

from __future__ import annotations

import re

from fleet.conf import ConfigError

ROOT = "fleet"
VERSION = "@v1"
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def check_chunk(value: str, what: str) -> str:
    """A site, robot or camera name must be one key chunk; the error says which name is wrong."""
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise ConfigError(f"{what} {value!r} is not a valid key chunk (letters, digits, '_', '-', '.')")
    return value


def _base(site: str) -> str:
    return f"{ROOT}/{VERSION}/{check_chunk(site, 'site')}"


def image(site: str, robot_id: str, camera: str) -> str:
    return f"{_base(site)}/{check_chunk(robot_id, 'robot_id')}/camera/{check_chunk(camera, 'camera')}/image"


def pose(site: str, robot_id: str) -> str:
    return f"{_base(site)}/{check_chunk(robot_id, 'robot_id')}/pose"


def anomalies(site: str, robot_id: str, camera: str) -> str:
    return f"{_base(site)}/{check_chunk(robot_id, 'robot_id')}/anomalies/{check_chunk(camera, 'camera')}"


def stats(site: str, robot_id: str) -> str:
    return f"{_base(site)}/{check_chunk(robot_id, 'robot_id')}/stats"


def robot_alive(site: str, robot_id: str) -> str:
    return f"{_base(site)}/{check_chunk(robot_id, 'robot_id')}/alive"


def detector_alive(site: str, detector_id: str) -> str:
    return f"{_base(site)}/detector/{check_chunk(detector_id, 'detector_id')}/alive"


def store_reference(site: str) -> str:
    return f"{_base(site)}/store/reference"


def store_calibration(site: str) -> str:
    return f"{_base(site)}/store/calibration"


def store_status(site: str) -> str:
    """The store's periodic ``StoreStats`` (its recorder's health: a full disk shows in the monitor)."""
    return f"{_base(site)}/store/status"


def fleet_status(site: str) -> str:
    """Where ``fleetwatch up`` says what the fleet is doing (``FleetStatus``: preparing, running)."""
    return f"{_base(site)}/fleet/status"


# Wildcard selectors for subscribers.
def robot_all(site: str, robot_id: str) -> str:
    return f"{_base(site)}/{check_chunk(robot_id, 'robot_id')}/**"


def all_robots_all(site: str) -> str:
    """Everything under every robot (and, as a wildcard, the ``store``/``detector`` chunks too)."""
    return f"{_base(site)}/*/**"


def robot_images(site: str, robot_id: str) -> str:
    return f"{_base(site)}/{check_chunk(robot_id, 'robot_id')}/camera/*/image"


def all_images(site: str) -> str:
    return f"{_base(site)}/*/camera/*/image"


def all_poses(site: str) -> str:
    return f"{_base(site)}/*/pose"


def all_anomalies(site: str) -> str:
    return f"{_base(site)}/*/anomalies/*"


def all_stats(site: str) -> str:
    return f"{_base(site)}/*/stats"


def all_robots_alive(site: str) -> str:
    return f"{_base(site)}/*/alive"


def all_detectors_alive(site: str) -> str:
    return f"{_base(site)}/detector/*/alive"


_PARSE = re.compile(
    rf"^{ROOT}/{re.escape(VERSION)}/(?P<site>[^/]+)/(?P<robot_id>[^/]+)/"
    r"(?:(?P<subject>pose|stats|alive)|camera/(?P<cam_i>[^/]+)/(?P<image>image)|(?P<anom>anomalies)/(?P<cam_a>[^/]+))$"
)


class KeyInfo(tuple):
    """(site, robot_id, subject, camera|None) parsed from a key."""

    __slots__ = ()

    def __new__(cls, site: str, robot_id: str, subject: str, camera: str | None):
        return super().__new__(cls, (site, robot_id, subject, camera))

    site = property(lambda s: s[0])
    robot_id = property(lambda s: s[1])
    subject = property(lambda s: s[2])
    camera = property(lambda s: s[3])


def parse(key: str) -> KeyInfo:
    """Split a robot key into its parts; an unknown layout is a ``ValueError`` naming the key."""
    m = _PARSE.match(str(key))
    if not m or m["robot_id"] in ("store", "detector"):
        raise ValueError(f"not a fleetwatch robot key: {key!r}")
    if m["image"]:
        return KeyInfo(m["site"], m["robot_id"], "image", m["cam_i"])
    if m["anom"]:
        return KeyInfo(m["site"], m["robot_id"], "anomalies", m["cam_a"])
    return KeyInfo(m["site"], m["robot_id"], m["subject"], None)
