"""Which frames this detector processes: robot ownership by rendezvous hashing, mailboxes, hand-over.

A detector pinned to robots owns exactly those. The others share all robots by rendezvous hashing of
robot ids over the live detector ids: deterministic (every detector computes the same owner from the same
membership), and only the robots of a joining / leaving detector move. Hand-over:

- frames of robots this detector does not own go to a short per-camera backlog (``backlog_s`` of
  frames), and every report on the bus is followed (which frame seqs were reported);
- a detector that *loses* a robot stops taking its live frames at once (a frame being processed is
  finished); the frame waiting in its mailbox and frames held from an earlier hand-over are still
  processed (the new owner may have joined after they were published and never received them);
- a detector that *gains* a robot waits a grace period — ``handover_s``, or twice its own slowest recent
  frame if longer (the previous owner may be finishing one), at most ``backlog_s`` / 2 — then processes
  the backlog frames no detector reported (re-checked as each is taken), then the live stream.

Overload: each camera has a 1-slot mailbox; a new frame replaces an unprocessed one (newest wins) and the
replaced one is counted as a drop, never silently lost.
"""

from __future__ import annotations

import hashlib
import logging
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from detector.publish import ServiceStats
from fleet.config import CameraConf
from fleet.events import Event
from fleet.messages import Frame

log = logging.getLogger(__name__)


def rendezvous_owner(robot_id: str, detectors: Sequence[str]) -> str | None:
    """Highest-random-weight owner of ``robot_id`` among ``detectors`` (deterministic on every host)."""
    best, best_w = None, b""
    for d in sorted(detectors):
        w = hashlib.blake2b(f"{d}\x00{robot_id}".encode(), digest_size=8).digest()
        if best is None or w > best_w:
            best, best_w = d, w
    return best


def assign(robots: Sequence[str], detectors: Sequence[str]) -> dict[str, list[str]]:
    """Detector id → robots it serves under rendezvous hashing."""
    out: dict[str, list[str]] = {d: [] for d in detectors}
    for r in robots:
        o = rendezvous_owner(r, detectors)
        if o is not None:
            out[o].append(r)
    return out


@dataclass
class Item:
    """A received frame: the decoded message, when it arrived, and when its publisher sent it."""

    frame: Frame
    recv_ns: int
    sent_ns: int | None  # publisher's wall-clock stamp (attachment), for latency

    @property
    def start_ns(self) -> int:
        return self.sent_ns if self.sent_ns is not None else self.recv_ns


@dataclass
class Camera:
    """One camera of a candidate robot and the frames waiting for it."""

    robot_id: str
    conf: CameraConf
    mailbox: deque[Item] = field(default_factory=lambda: deque(maxlen=1))
    handover: deque[Item] = field(default_factory=deque)  # held frames to process (before live ones)
    backlog: deque[Item] = field(default_factory=deque)  # frames of a robot not owned (yet)


class Ownership:
    """Membership, owned robots and every waiting frame, under one condition variable."""

    def __init__(self, detector_id: str, cameras: dict[tuple[str, str], Camera], *, pinned: bool,
                 stats: ServiceStats, handover_s: float, backlog_s: float) -> None:
        self.id = detector_id
        self.cams = cameras
        self.pinned = pinned
        self.stats = stats
        self.handover_s, self.backlog_s = handover_s, backlog_s
        for cam in cameras.values():
            cam.backlog = deque(maxlen=max(4, int(np.ceil(cam.conf.rate_hz * backlog_s))))
        self.robots = sorted({c.robot_id for c in cameras.values()})
        self.cv = threading.Condition()
        self.owned: set[str] = set(self.robots) if pinned else set()
        self.pending: dict[str, float] = {}  # robot → monotonic time it becomes owned
        self.members: set[str] = {detector_id}
        # (seq, stamp) of recently reported frames per camera: seq alone repeats when an agent restarts
        self.reported: dict[tuple[str, str], deque[tuple[int, float]]] = {k: deque(maxlen=256) for k in cameras}
        self._frame_s: deque[float] = deque(maxlen=20)  # recent per-frame processing times (grace)

    def owned_robots(self) -> list[str]:
        with self.cv:
            return sorted(self.owned)

    # -- frames in
    def file(self, cam: Camera, item: Item) -> None:
        """A frame arrived: into the mailbox of an owned robot (replacing one = a drop), else the backlog."""
        with self.cv:
            if cam.robot_id in self.owned:
                self.stats.count(cam.robot_id, "frames")
                if len(cam.mailbox) == cam.mailbox.maxlen:
                    self.stats.count(cam.robot_id, "drops")
                cam.mailbox.append(item)
                self.cv.notify_all()
            else:
                cam.backlog.append(item)

    def mark_reported(self, robot_id: str, camera: str, seq: int, stamp: float) -> None:
        """A report of this frame is on the bus (ours or another detector's)."""
        key = (robot_id, camera)
        if key in self.reported:
            with self.cv:
                self.reported[key].append((seq, stamp))

    def frame_done(self, seconds: float) -> None:
        with self.cv:
            self._frame_s.append(seconds)

    def next(self, stop_event: Event) -> tuple[Camera, Item] | None:
        """The next frame to process, oldest first (held hand-over frames before live ones); None on stop."""
        with self.cv:
            while not stop_event.is_set():
                best = None
                for cam in self.cams.values():
                    if cam.robot_id not in self.owned and not cam.handover:
                        continue
                    q = cam.handover or cam.mailbox
                    if q and (best is None or q[0].recv_ns < best[1][0].recv_ns):
                        best = (cam, q)
                if best is not None:
                    cam, q = best
                    item = q.popleft()
                    if q is cam.handover:  # a hand-over frame counts as received now…
                        if (item.frame.seq, item.frame.stamp) in self.reported[(cam.robot_id, cam.conf.name)]:
                            continue  # …unless the previous owner's report arrived meanwhile
                        self.stats.count(cam.robot_id, "frames")
                    return cam, item
                self.cv.wait(0.1)
        return None

    def wake(self) -> None:
        with self.cv:
            self.cv.notify_all()

    # -- membership
    def member(self, detector_id: str, alive: bool) -> None:
        """A detector's liveliness token appeared or went; ownership follows."""
        with self.cv:
            if alive:
                self.members.add(detector_id)
            elif detector_id != self.id:
                self.members.discard(detector_id)
            self._reassign()

    def join(self) -> None:
        """This detector enters the pool (its token is declared): compute what it owns."""
        with self.cv:
            self._reassign()

    def _reassign(self) -> None:
        """Recompute ownership from the membership (called with ``self.cv`` held)."""
        if self.pinned:
            return
        mine = {r for r in self.robots if rendezvous_owner(r, sorted(self.members)) == self.id}
        lost = self.owned - mine
        for r in lost:
            self.owned.discard(r)
            for (rid, _), cam in self.cams.items():
                if rid == r:  # the live frame waiting is finished here, like held hand-over frames: the
                    # new owner may have joined after it was published (a restarted detector) and never
                    # received it; if it holds it too, its grace + "already reported" check skips it.
                    cam.handover.extend(cam.mailbox)
                    cam.mailbox.clear()
        for r in list(self.pending):
            if r not in mine:
                del self.pending[r]
        grace = min(max(self.handover_s, 2.0 * max(self._frame_s, default=0.0)),
                    0.5 * self.backlog_s)  # never longer than the backlog can bridge
        due = time.monotonic() + grace
        for r in mine - self.owned:
            self.pending.setdefault(r, due)
        if lost:
            log.info("%s: hands over %s (members %s)", self.id, sorted(lost), sorted(self.members))

    def activate_due(self) -> None:
        """Robots whose grace has passed become owned; their unreported backlog frames are held to process."""
        now = time.monotonic()
        with self.cv:
            for r, t in list(self.pending.items()):
                if t > now:
                    continue
                del self.pending[r]
                self.owned.add(r)
                n = 0
                for (rid, cname), cam in self.cams.items():
                    if rid != r:
                        continue
                    done = set(self.reported[(rid, cname)])
                    for it in cam.backlog:
                        if (it.frame.seq, it.frame.stamp) not in done:
                            cam.handover.append(it)
                            n += 1
                    cam.backlog.clear()
                log.info("%s: now serves %s (%d held frames to report)", self.id, r, n)
                self.cv.notify_all()
