"""The detector service's output: one ``AnomalyReport`` per processed frame, ``Stats`` per robot, and the
counters behind them.

Why counters here and not in the parts that find the problems: the frame intake counts frames and drops,
the comparison counts cannot-compare reasons, the publisher counts reports and latencies — and ``Stats``
must be one consistent snapshot of all of them. ``ServiceStats`` has its own lock, taken for a few
assignments only, so any part may count while holding its own lock.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Literal

import numpy as np

from fleet import bus, keys, messages
from fleet.report import reason_class

if TYPE_CHECKING:
    import zenoh

log = logging.getLogger(__name__)

Counter = Literal["frames", "reports", "drops", "errors", "cannot_compare"]


@dataclass
class RobotStats:
    frames: int = 0  # frames taken for processing (a replaced mailbox frame included, as a drop)
    reports: int = 0
    drops: int = 0  # frames replaced in a mailbox before they were processed (newest wins)
    errors: int = 0  # malformed input, pipeline failures
    cannot_compare: int = 0
    latencies: deque = field(default_factory=lambda: deque(maxlen=200))  # ms, capture → publish
    done_times: deque = field(default_factory=lambda: deque(maxlen=200))  # monotonic s of each report


class ServiceStats:
    """Per-robot counters, the Δ in use per camera, and problem logging that never floods."""

    def __init__(self, detector_id: str, robots: Iterable[str]) -> None:
        self.detector_id = detector_id
        self.lock = threading.Lock()
        self.robots: dict[str, RobotStats] = {r: RobotStats() for r in robots}
        self.deltas: dict[tuple[str, str], float] = {}  # (robot_id, camera) → Δ in use
        self._reasons: dict[str, int] = {}

    def count(self, robot_id: str | None, counter: Counter, n: int = 1) -> None:
        st = self.robots.get(robot_id) if robot_id is not None else None
        if st is not None:
            with self.lock:
                setattr(st, counter, getattr(st, counter) + n)

    def note(self, robot_id: str | None, reason: str, counter: Counter = "errors") -> None:
        """Count a problem and log it (first time per kind of reason at WARNING, then every 100th)."""
        self.count(robot_id, counter)
        key = reason_class(reason)[:120]  # numbers (seq, stamps, counts) out: one key per kind of problem
        with self.lock:
            if key not in self._reasons and len(self._reasons) >= 1024:
                self._reasons.clear()  # bounded: at worst a reason is logged at WARNING once more
            n = self._reasons[key] = self._reasons.get(key, 0) + 1
        if n == 1 or n % 100 == 0:
            log.warning("%s: %s (%d× so far)", self.detector_id, reason, n)

    def set_delta(self, robot_id: str, camera: str, delta: float) -> None:
        with self.lock:
            self.deltas[(robot_id, camera)] = delta

    def reported(self, robot_id: str, latency_ms: float) -> None:
        st = self.robots[robot_id]
        with self.lock:
            st.reports += 1
            st.latencies.append(latency_ms)
            st.done_times.append(time.monotonic())

    def message(self, robot_id: str) -> messages.Stats:
        """The ``Stats`` message of one robot now (fps over the last 10 s, latency percentiles)."""
        st = self.robots[robot_id]
        now = time.monotonic()
        with self.lock:
            lat = np.asarray(st.latencies, dtype=np.float64)
            recent = [t for t in st.done_times if now - t <= 10.0]
            deltas = {c: d for (r, c), d in self.deltas.items() if r == robot_id}
            counts = (st.frames, st.reports, st.drops, st.errors, st.cannot_compare)
        fps = (len(recent) - 1) / (recent[-1] - recent[0]) if len(recent) >= 2 and recent[-1] > recent[0] else 0.0
        return messages.Stats(robot_id, self.detector_id, time.time(), float(fps),
                              float(np.percentile(lat, 50)) if len(lat) else 0.0,
                              float(np.percentile(lat, 95)) if len(lat) else 0.0, *counts, deltas)

    def summary(self) -> dict[str, tuple[int, int, int, int]]:
        with self.lock:
            return {r: (s.frames, s.reports, s.drops, s.errors) for r, s in self.robots.items()}


class ReportPublisher:
    """Puts reports (reliable, BLOCK, express: a report is never dropped) and stats on the bus."""

    def __init__(self, session: zenoh.Session, site: str, detector_id: str, stats: ServiceStats) -> None:
        self.session, self.site, self.detector_id, self.stats = session, site, detector_id, stats
        self._publishers: dict[tuple[str, str], zenoh.Publisher] = {}
        self._lock = threading.Lock()

    def report(self, rep: messages.AnomalyReport, start_ns: int) -> None:
        """Publish one report; its latency runs from ``start_ns`` (the frame's publisher stamp) to now."""
        import zenoh

        k = (rep.robot_id, rep.camera)
        with self._lock:
            pub = self._publishers.get(k)
            if pub is None:
                pub = self._publishers[k] = self.session.declare_publisher(
                    keys.anomalies(self.site, *k), encoding=zenoh.Encoding(bus.MSGPACK),
                    congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        rep.latency_ms = (time.time_ns() - start_ns) / 1e6
        pub.put(zenoh.ZBytes(messages.encode(rep)),
                attachment=zenoh.ZBytes(messages.attachment(rep.seq, self.detector_id)))
        self.stats.reported(rep.robot_id, rep.latency_ms)

    def stats_of(self, robots: Iterable[str]) -> None:
        import zenoh

        for rid in robots:
            self.session.put(keys.stats(self.site, rid), zenoh.ZBytes(messages.encode(self.stats.message(rid))),
                             encoding=zenoh.Encoding(bus.MSGPACK))

    def close(self) -> None:
        with self._lock:
            for p in self._publishers.values():
                p.undeclare()
            self._publishers.clear()
