"""Scale-out: detector processes share robots by rendezvous hashing over live members; hand-over without a
duplicate or a missing report when one joins or leaves; a SIGKILLed detector restarted loses nothing after."""

from __future__ import annotations

import threading
import time
from collections import Counter

import pytest
from conftest import diff_pipeline, view, wait_until, write_clean_run
from test_service import Robot

from fleet import bus, keys, messages
from fleetwatch.procs import SPAWN

SC = {"handover_s": 0.6, "stats_period_s": 0.5, "store_wait_s": 30.0}


def start_store(children, conf, run):
    from store import serve

    ready = SPAWN.Event()
    pe = children.spawn(serve.main, conf, [run], name="store", ready_event=ready, pipeline_factory=diff_pipeline,
                        serve_conf={"calibration_pairs": 4})
    assert ready.wait(60), "store did not start"
    return pe


def start_detector(children, conf, did):
    from detector import service

    ready = SPAWN.Event()
    pe = children.spawn(service.main, conf, did, None, name=did, ready_event=ready, service_conf=SC,
                        pipeline_factory=diff_pipeline)
    assert ready.wait(60), f"{did} did not start"
    return pe


class Fleet:
    """Robots publishing a corridor pass (5 Hz frames, 20 Hz poses) from a thread, looping along the wall."""

    def __init__(self, client, conf, robots, every: int = 4):
        self.every = every  # a frame every ``every`` pose ticks (20 Hz)
        self.robots = [Robot(client, conf, r) for r in robots]
        self.sent: dict[str, list[tuple[int, float]]] = {r: [] for r in robots}  # seq, wall time
        self.stop = threading.Event()
        self.imgs = [view(0.1 * k) for k in range(25)]
        self.t = threading.Thread(target=self._run)
        self.t.start()

    def _run(self):
        import cv2

        jpegs = [cv2.imencode(".jpg", im)[1].tobytes() for im in self.imgs]
        i = 0
        t0 = 100.0
        while not self.stop.is_set():
            t = t0 + i / 20.0
            k = (i // 4) % 25
            for r in self.robots:
                r.pose(t, 0.1 * k)
                if i % self.every == 0:
                    seq = r.frame(t, None, data=jpegs[k])
                    self.sent[r.id].append((seq, time.monotonic()))
            i += 1
            time.sleep(0.05)

    def close(self):
        self.stop.set()
        self.t.join(10)
        for r in self.robots:
            r.close()

    def sent_after(self, t: float) -> set[tuple[str, int]]:
        """(robot, seq) of the frames published after monotonic time ``t``."""
        return {(r, s) for r, v in list(self.sent.items()) for s, w in list(v) if w > t}


def reported(col, detector: str | None = None, frames: set | None = None) -> set[tuple[str, int]]:
    """(robot, seq) reported (by ``detector``, among ``frames``) so far."""
    return {(x.robot_id, x.seq) for x in col.snapshot()
            if (detector is None or x.detector_id == detector) and (frames is None or (x.robot_id, x.seq) in frames)}


def robots_of(frames: set[tuple[str, int]]) -> set[str]:
    return {r for r, _ in frames}


def final_stats(stats, detector: str, since: float) -> None:
    """Wait for the Stats a detector publishes as it stops: the first stamped after it was told to (``since``,
    wall clock) — once its stop event is set it publishes no periodic ones."""
    wait_until(lambda: any(s.detector_id == detector and s.stamp >= since for s in stats.snapshot()), 10,
               f"{detector}'s final stats")


def test_two_detectors_four_robots_no_duplicate_no_missing(router, write_fleet, tmp_path, children, collect):
    robots = ["r1", "r2", "r3", "r4"]
    conf = write_fleet(router.endpoint, robots, store="record_anomalies = false", detector="delta = 0.2")
    run = write_clean_run(tmp_path / "clean.mcap", "r1", conf)
    start_store(children, conf, run)
    with bus.open_session(bus.client_of(conf.bus)) as client:
        col = collect(client, keys.all_anomalies(conf.site), messages.AnomalyReport)
        stats = collect(client, keys.all_stats(conf.site), messages.Stats)
        d1 = start_detector(children, conf, "d1")
        t0 = time.monotonic()
        fleet = Fleet(client, conf, robots, every=8)  # 4 robots × 2.5 Hz
        wait_until(lambda: robots_of(reported(col, "d1", fleet.sent_after(t0))) == set(robots), 20,
                   "d1 to report every robot")
        d2 = start_detector(children, conf, "d2")
        t_d2_start = time.monotonic()
        wait_until(lambda: len(reported(col, "d2", fleet.sent_after(t_d2_start))) >= 5, 20,
                   "d2 to take its share")
        t_d2_stop, t_d2_stop_wall = time.monotonic(), time.time()
        assert children.stop(d2) == 0  # graceful leave
        # after d2 left (plus the hand-over grace), d1 reports every robot
        wait_until(lambda: robots_of(reported(col, "d1", fleet.sent_after(t_d2_stop + 1.5))) == set(robots), 20,
                   "d1 to take d2's robots over")
        fleet.close()
        sent = {(r, s) for r, v in fleet.sent.items() for s, _ in v}
        col.wait_for(lambda items: {(x.robot_id, x.seq) for x in items} >= sent, 20)
        t_d1_stop = time.time()
        assert children.stop(d1) == 0  # its final Stats carry its drop counts
        final_stats(stats, "d2", t_d2_stop_wall)
        final_stats(stats, "d1", t_d1_stop)
        reps = col.snapshot()
        counts = Counter((x.robot_id, x.seq) for x in reps)
        dups = {k: v for k, v in counts.items() if v > 1}
        assert not dups, f"duplicate reports: {dups}"
        assert set(counts) <= sent
        # no frame lost in a hand-over: a frame without a report is one a detector counted as dropped
        # (newest-frame-wins under overload — a loaded CI machine may drop a few)
        last = {(s.detector_id, s.robot_id): s.drops for s in stats.snapshot()}
        drops = sum(last.values())
        missing = sorted(sent - set(counts))
        when = {(r, s): w for r, v in fleet.sent.items() for s, w in v}
        assert len(missing) <= drops, (f"{len(missing)} frames never reported, {drops} dropped; sent at (s after "
                                       f"d2 stop): {[(k, round(when[k] - t_d2_stop, 2)) for k in missing[:20]]}")
        assert len(counts) >= 0.9 * len(sent)
        by = Counter(x.detector_id for x in reps)
        assert by["d1"] > 0 and by["d2"] > 0, by  # the work was shared while both were up
        d2_robots = {x.robot_id for x in reps if x.detector_id == "d2"}
        assert d2_robots and d2_robots != set(robots)
        # after d2 left (plus the hand-over grace), d1 reports every robot
        late = {r for r, v in fleet.sent.items() for s, w in v if w > t_d2_stop + 1.5}
        d1_late = {x.robot_id for x in reps if x.detector_id == "d1" and (x.robot_id, x.seq) in
                   {(r, s) for r, v in fleet.sent.items() for s, w in v if w > t_d2_stop + 1.5}}
        assert d1_late == late == set(robots)
        assert all(x.report.status == "ok" for x in reps), Counter(x.report.reason for x in reps)


def test_detector_killed_and_restarted_loses_no_report_after_restart(router, write_fleet, tmp_path, children,
                                                                     collect):
    """d2 is SIGKILLed mid-stream (no goodbye, its frame in flight lost): d1 takes its robots over from the
    frames it held, d2 restarts and takes them back — every frame reported once, before and after."""
    robots = ["r1", "r2", "r3", "r4"]
    conf = write_fleet(router.endpoint, robots, store="record_anomalies = false", detector="delta = 0.2")
    run = write_clean_run(tmp_path / "clean.mcap", "r1", conf)
    start_store(children, conf, run)
    with bus.open_session(bus.client_of(conf.bus)) as client:
        col = collect(client, keys.all_anomalies(conf.site), messages.AnomalyReport)
        stats = collect(client, keys.all_stats(conf.site), messages.Stats)
        d1 = start_detector(children, conf, "d1")
        d2 = start_detector(children, conf, "d2")
        t0 = time.monotonic()
        fleet = Fleet(client, conf, robots, every=8)
        wait_until(lambda: len(reported(col, "d2", fleet.sent_after(t0))) >= 5, 20, "d2 to take its share")
        d2[0].kill()
        d2[0].join(5)
        assert d2[0].exitcode == -9
        t_kill = time.monotonic()
        # d1 takes over (grace 0.6 s) and catches up before d2 returns
        wait_until(lambda: robots_of(reported(col, "d1", fleet.sent_after(t_kill + 1.0))) == set(robots), 20,
                   "d1 to take the killed detector's robots over")
        d2b = start_detector(children, conf, "d2")
        t_restart = time.monotonic()
        wait_until(lambda: len(fleet.sent_after(t_restart)) >= 20
                   and len(reported(col, "d2", fleet.sent_after(t_restart))) >= 5, 20,
                   "the restarted d2 to take its robots back")
        fleet.close()
        sent = {(r, s) for r, v in fleet.sent.items() for s, _ in v}
        after = {(r, s) for r, v in fleet.sent.items() for s, w in v if w >= t_restart}
        col.wait_for(lambda items: {(x.robot_id, x.seq) for x in items} >= sent, 20)
        t_stop = time.time()
        assert children.stop(d2b) == 0 and children.stop(d1) == 0
        final_stats(stats, "d2", t_stop)
        final_stats(stats, "d1", t_stop)
        reps = col.snapshot()
        counts = Counter((x.robot_id, x.seq) for x in reps)
        assert max(counts.values()) == 1, {k: v for k, v in counts.items() if v > 1}
        drops = sum({(s.detector_id, s.robot_id): s.drops for s in stats.snapshot()}.values())
        missing_after = after - set(counts)
        assert len(after) >= 20 and len(missing_after) <= drops, sorted(missing_after)
        # even the frames published while d2 was dead were reported (by d1, from what it held)
        during = {(r, s) for r, v in fleet.sent.items() for s, w in v if t_kill <= w < t_restart}
        when = {(r, s): w for r, v in fleet.sent.items() for s, w in v}
        lost = sorted(during - set(counts))
        assert len(lost) <= drops, [(k, round(when[k] - t_kill, 2)) for k in lost]
        by = Counter(x.detector_id for x in reps if (x.robot_id, x.seq) in during)
        assert by["d1"] >= 0.8 * len(during), by  # d1 served them all (d2's return may take the last few)
        assert {x.detector_id for x in reps if (x.robot_id, x.seq) in after} == {"d1", "d2"}


@pytest.mark.parametrize("pinned", [["r1"], ["r2"]])
def test_pinned_robots_by_configuration(router, write_fleet, tmp_path, collect, pinned):
    """``--robots`` / ``detector.robots`` pin a detector to robots: it serves those and ignores the rest."""
    from detector import service
    from store import serve

    conf = write_fleet(router.endpoint, ["r1", "r2"], store="record_anomalies = false", detector="delta = 0.2")
    run = write_clean_run(tmp_path / "clean.mcap", "r1", conf)
    stop, s_ready, d_ready = threading.Event(), threading.Event(), threading.Event()
    ts = [threading.Thread(target=serve.main, args=(conf, [run], stop),
                           kwargs=dict(ready_event=s_ready, pipeline_factory=diff_pipeline))]
    ts[0].start()
    assert s_ready.wait(60)
    ts.append(threading.Thread(target=service.main, args=(conf, "d1", pinned, stop),
                               kwargs=dict(ready_event=d_ready, pipeline_factory=diff_pipeline)))
    ts[1].start()
    try:
        assert d_ready.wait(60)
        with bus.open_session(bus.client_of(conf.bus)) as client:
            col = collect(client, keys.all_anomalies(conf.site), messages.AnomalyReport)
            fleet = Fleet(client, conf, ["r1", "r2"])
            wait_until(lambda: sum(len(v) for v in fleet.sent.values()) >= 16, 10, "8 frames of each robot")
            fleet.close()
            # every frame of the pinned robot reported; the other's, processed in between, would be in by then
            mine = {(r, s) for r, v in fleet.sent.items() for s, _ in v if r in pinned}
            assert col.wait_for(lambda items: {(x.robot_id, x.seq) for x in items} >= mine, 10)
            assert {x.robot_id for x in col.snapshot()} == set(pinned)
    finally:
        stop.set()
        for t in ts:
            t.join(30)
