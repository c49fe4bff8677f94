"""Publish an MCAP recording into the bus, with its original timing or as fast as possible.

``fleetwatch replay FILE.mcap [--rate R|max] [--loop] [--as ROBOT]`` (``fleetwatch.commands.replay``; a ROS
bag given there is published through the agent's loop instead, ``fleetwatch/rosbag_run.py``).
Frames, poses and reports go to the keys they were recorded from, as the exact bytes recorded
(byte-identical to what the robot sent), with congestion control BLOCK and reliable delivery, so nothing
is dropped: a replay is a test input and must be complete. ``--as`` rewrites the robot id in keys and
messages (play yesterday's run as a new robot). A looped replay re-stamps each further pass past the previous
one, so stamps keep increasing.
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path
from typing import Any

import msgspec

from fleet import keys, messages
from store import mcap_io

log = logging.getLogger(__name__)


def _key(site: str, raw: mcap_io.RawMessage, robot_id: str) -> str:
    if raw.kind == "frame":
        return keys.image(site, robot_id, raw.camera or "")
    if raw.kind == "pose":
        return keys.pose(site, robot_id)
    return keys.anomalies(site, robot_id, raw.camera or "")


def _rewrite(raw: mcap_io.RawMessage, as_robot: str | None, shift: float) -> tuple[bytes, int]:
    """(payload, seq): the recorded bytes, or re-encoded with a new robot id / shifted stamp."""
    msg = raw.decode()
    if as_robot is None and shift == 0.0:
        return raw.data, msg.seq
    changes: dict[str, Any] = {}
    if as_robot is not None:
        changes["robot_id"] = as_robot
    if shift:
        changes["stamp"] = msg.stamp + shift
    return messages.encode(msgspec.structs.replace(msg, **changes)), msg.seq


def _publisher(session: Any, key: str, kind: str) -> Any:
    import zenoh

    from fleet import bus

    return session.declare_publisher(key, encoding=zenoh.Encoding(bus.MSGPACK),
                                     congestion_control=zenoh.CongestionControl.BLOCK,
                                     reliability=zenoh.Reliability.RELIABLE, express=kind == "frame")


def replay(session: Any, path: str | Path, site: str, rate: float | None = 1.0, as_robot: str | None = None,
           loop: bool = False, stop_event: threading.Event | Any = None, robots: list[str] | None = None,
           wait_subscribers_s: float = 0.0) -> int:
    """Publish the recording at ``path``; ``rate`` None = as fast as possible. Returns messages published.

    Publishers for every channel of the file are declared first; ``wait_subscribers_s`` > 0 then waits up
    to that long until one has a subscriber (a replay into an empty bus publishes into the void).
    Raises ``McapFormatError`` for a file that cannot be read at all.
    """
    if rate is not None and not rate > 0:
        raise ValueError(f"rate {rate!r}: expected a positive number or None (as fast as possible)")
    if as_robot is not None:
        keys.check_chunk(as_robot, "--as robot id")
    path = Path(path)
    if not path.is_file():
        raise mcap_io.McapFormatError(f"{path}: recording does not exist")
    stop = stop_event if stop_event is not None else threading.Event()
    pubs: dict[str, Any] = {}
    sent = bad = 0
    shift = 0.0
    wanted = None if robots is None else set(robots)
    channels = [c for c in mcap_io.wire_channels(path)
                if c[0] != "camera_info" and (wanted is None or c[1] in wanted)]
    in_file = sorted({robot_id for _, robot_id, _ in channels})
    if as_robot is not None and len(in_file) > 1:
        raise ValueError(f"{path} holds robots {in_file}: --as needs one, pick it with --robot")
    try:
        for kind, robot_id, camera in channels:
            raw = mcap_io.RawMessage(kind, robot_id, camera, 0, b"")
            key = _key(site, raw, as_robot or robot_id)
            pubs[key] = _publisher(session, key, kind)
        end = time.monotonic() + wait_subscribers_s
        while (wait_subscribers_s > 0 and time.monotonic() < end and not stop.is_set()
               and not any(p.matching_status.matching for p in pubs.values())):
            stop.wait(0.05)
        while not stop.is_set():
            first_ns = last_ns = None
            wall0 = time.monotonic()
            for raw in mcap_io.read_raw(path, robots):
                if stop.is_set():
                    break
                if first_ns is None:
                    first_ns = raw.log_time_ns
                last_ns = raw.log_time_ns
                if rate is not None:
                    delay = wall0 + (raw.log_time_ns - first_ns) / 1e9 / rate - time.monotonic()
                    if delay > 0 and stop.wait(delay):
                        break
                robot_id = as_robot or raw.robot_id
                try:
                    payload, seq = _rewrite(raw, as_robot, shift)
                except messages.MessageError as e:
                    bad += 1
                    log.warning("replay: skipping undecodable %s of %s: %s", raw.kind, raw.robot_id, e)
                    continue
                key = _key(site, raw, robot_id)
                pub = pubs.get(key)
                if pub is None:
                    pub = pubs[key] = _publisher(session, key, raw.kind)
                pub.put(payload, attachment=messages.attachment(seq, robot_id))
                sent += 1
            if not loop or first_ns is None or last_ns is None:
                break
            shift += (last_ns - first_ns) / 1e9 + 0.2
    finally:
        for p in pubs.values():
            p.undeclare()
    log.info("replayed %d messages from %s (%d undecodable skipped)", sent, path, bad)
    return sent
