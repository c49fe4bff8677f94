"""A message's robot must be its key's robot: the one check every ingest path makes after decoding.

Why: the router's access control (``fleet.roles``) lets robot ``r1`` publish only on ``r1``'s keys, and a
detector only on ``.../anomalies/*`` and ``.../stats`` — but the robot id a receiver acts on is inside the
payload. A payload claiming ``r2`` on ``r1``'s key (a robot speaking for another, or a report filed under
the wrong robot) would get past the ACL; checking it against the key closes that gap. Receivers drop such a
message and count it as malformed, like any other bad message (never an exception out of a callback).
"""

from __future__ import annotations

from typing import Any

from fleet import keys, messages


def check(key: str, msg: Any) -> Any:
    """``msg`` if its ``robot_id`` (and ``camera``, where it has one) are those of ``key``; else
    ``MessageError`` naming both."""
    try:
        info = keys.parse(str(key))
    except ValueError as e:
        raise messages.MessageError(str(e)) from e
    camera = getattr(msg, "camera", None)
    if msg.robot_id != info.robot_id or (info.camera is not None and camera is not None and camera != info.camera):
        claimed = msg.robot_id + (f"/{camera}" if camera is not None else "")
        raise messages.MessageError(f"message of {claimed!r} published on key {key} (robot {info.robot_id!r}"
                                    + (f", camera {info.camera!r})" if info.camera is not None else ")"))
    return msg


def decode(key: str, data: bytes, typ: type) -> Any:
    """``messages.decode`` then ``check``: a ``MessageError`` for a malformed payload or a foreign robot."""
    return check(key, messages.decode(data, typ))
