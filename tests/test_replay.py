"""Recording from the bus and replaying into it: ``fleetwatch store record`` writes exactly what was
published (and survives garbage), ``fleetwatch replay`` delivers every message, with its timing, and
``--as`` plays a run as another robot. A router is opened in this process; the CLIs join as clients."""

from __future__ import annotations

import contextlib
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import numpy as np
import pytest
from conftest import wait_until

from fleet import bus, config, keys, messages
from fleet.geometry import CameraModel, Pose
from fleet.messages import Frame, PoseMsg, Stats
from store import mcap_io

FLEETWATCH = [sys.executable, "-m", "fleetwatch"]
MODEL = CameraModel(160, 120, 100.0, 100.0, 80.0, 60.0)


def write_config(root: Path, endpoint: str) -> Path:
    path = root / "fleet.toml"
    path.write_text(
        f'site = "t"\n[bus]\nmode = "router"\nlisten = ["{endpoint}"]\n'
        '[[robots]]\nrobot_id = "r1"\n  [[robots.cameras]]\n  name = "front"\n'
        "  intrinsics = { width = 160, height = 120, fx = 100.0, fy = 100.0, cx = 80.0, cy = 60.0 }\n"
        "  extrinsics = { position = [0.2, 0.0, 1.2], orientation = [-0.5, 0.5, -0.5, 0.5] }\n")
    return path


def _jpeg(i: int, size: tuple[int, int] = (160, 120)) -> bytes:
    from fleet import images

    return images.encode(np.full((size[1], size[0], 3), (i * 17) % 256, np.uint8), "jpeg")


def run_messages(seconds: float = 1.5, frame_hz: float = 5.0, pose_hz: float = 10.0) -> list:
    out: list = [PoseMsg("r1", 50.0 + i / pose_hz, i, Pose((0.1 * i, 0.0, 0.0)))
                 for i in range(int(seconds * pose_hz))]
    out += [Frame("r1", "front", 50.0 + i / frame_hz + 0.01, i, "jpeg", 160, 120, _jpeg(i))  # real JPEGs: the
            for i in range(int(seconds * frame_hz))]                                          # recorder checks headers
    return sorted(out, key=lambda m: m.stamp)


class Collector:
    def __init__(self) -> None:
        self.samples: list[tuple[str, bytes, messages.Attachment | None, float]] = []
        self.lock = threading.Lock()

    def __call__(self, sample) -> None:
        att = messages.read_attachment(sample.attachment.to_bytes() if sample.attachment is not None else None)
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes(), att, time.monotonic()))

    def wait_for(self, n: int, timeout: float = 10.0) -> None:
        end = time.monotonic() + timeout
        while len(self.samples) < n and time.monotonic() < end:
            time.sleep(0.02)


@pytest.fixture
def fleet(tmp_path, router):
    """The test process is the router; the CLIs join it as clients."""
    cfg_path = write_config(tmp_path, router.endpoint)
    yield config.load(cfg_path), cfg_path, router.session


@contextlib.contextmanager
def client(conf: config.FleetConfig):
    with bus.open_session(bus.client_of(conf.bus)) as s:
        yield s


@pytest.fixture
def recording(tmp_path) -> tuple[Path, list]:
    path = tmp_path / "rec.mcap"
    msgs = run_messages()
    with mcap_io.RunWriter(path) as w:
        w.write_camera_info("r1", "front", MODEL)
        for m in msgs:
            w.write(m)
    return path, msgs


def _wait_matching(pubs, timeout: float = 15.0) -> None:
    wait_until(lambda: all(p.matching_status.matching for p in pubs), timeout, "the recorder to subscribe")


def _recorded(path: Path) -> list:
    """What a running recorder has flushed so far (its file is complete up to the last flushed chunk)."""
    try:
        return list(mcap_io.read_raw(path))
    except mcap_io.McapFormatError:  # not even the header flushed yet
        return []


def test_record_writes_what_was_published_and_survives_garbage(fleet, tmp_path):
    import zenoh

    conf, cfg_path, session = fleet
    out = tmp_path / "out.mcap"
    proc = subprocess.Popen([*FLEETWATCH, "store", "record", "--robot", "r1", "--out", str(out),
                             "--config", str(cfg_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    block = zenoh.CongestionControl.BLOCK
    pubs = {k: session.declare_publisher(k, congestion_control=block) for k in
            (keys.image(conf.site, "r1", "front"), keys.pose(conf.site, "r1"), keys.stats(conf.site, "r1"))}
    image_key, pose_key, stats_key = pubs
    try:
        _wait_matching(pubs.values())
        sent = []
        msgs = run_messages()
        for i, m in enumerate(msgs):
            data = messages.encode(m)
            pubs[image_key if isinstance(m, Frame) else pose_key].put(data, attachment=messages.attachment(m.seq, "r1"))
            sent.append(data)
            if i == 3:  # garbage, a frame claiming another robot, and a subject a run does not hold
                pubs[image_key].put(b"\x93not a frame")
                pubs[image_key].put(messages.encode(msgspec.structs.replace(m if isinstance(m, Frame) else msgs[1],
                                                                             robot_id="intruder")))
                pubs[stats_key].put(messages.encode(Stats("r1", "d", 1.0, 1, 1, 1, 1, 1, 0, 0, 0)))
        # everything published after the bad messages is on disk: the bad ones were handled before
        wait_until(lambda: len(_recorded(out)) >= len(sent) or proc.poll() is not None, 15, "the recording")
        assert proc.poll() is None, "the recorder died on a bad message"
        proc.send_signal(signal.SIGTERM)
        stdout, stderr = proc.communicate(timeout=20)
    finally:
        for p in pubs.values():
            p.undeclare()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr
    assert "2 bad messages skipped" in stdout
    back = list(mcap_io.read_raw(out))
    assert [r.data for r in back] == sent  # byte-identical, in order, nothing lost, nothing extra
    assert list(mcap_io.read_messages(out)) == msgs
    assert mcap_io.read_camera_info(out) == {("r1", "front"): (MODEL, conf.robot("r1").cameras[0].extrinsics)}


def test_replay_rate_max_delivers_every_message_byte_identical(fleet, recording):
    conf, cfg_path, session = fleet
    path, msgs = recording
    got = Collector()
    sub = session.declare_subscriber(keys.robot_all(conf.site, "r1"), got)
    try:
        proc = subprocess.run([*FLEETWATCH, "replay", str(path), "--rate", "max", "--config", str(cfg_path),
                               "--wait-subscribers", "10"], capture_output=True, text=True, timeout=30)
        got.wait_for(len(msgs))
    finally:
        sub.undeclare()
    assert proc.returncode == 0, proc.stderr
    assert len(got.samples) == len(msgs)
    raws = list(mcap_io.read_raw(path))
    for kind in ("frame", "pose"):
        key = keys.image(conf.site, "r1", "front") if kind == "frame" else keys.pose(conf.site, "r1")
        received = [(d, a.seq) for k, d, a, _ in got.samples if k == key]
        assert received == [(r.data, r.decode().seq) for r in raws if r.kind == kind]


def test_replay_rate_1_keeps_the_original_timing(fleet, recording):
    from store.replay import replay

    conf, _, session = fleet
    path, msgs = recording
    got = Collector()
    sub = session.declare_subscriber(keys.robot_all(conf.site, "r1"), got)
    try:
        with client(conf) as c:
            n = replay(c, path, conf.site, rate=1.0, wait_subscribers_s=10)
        got.wait_for(len(msgs))
    finally:
        sub.undeclare()
    assert n == len(got.samples) == len(msgs)
    arrival = np.array([s[3] for s in got.samples])
    stamps = np.array([m.stamp for m in msgs])
    # loose bounds on a shared machine: the shape of the timeline, not a timing benchmark
    assert abs((arrival[-1] - arrival[0]) - (stamps[-1] - stamps[0])) < 0.4
    assert np.max(np.abs((arrival - arrival[0]) - (stamps - stamps[0]))) < 0.4


def test_replay_as_rewrites_the_robot_id(fleet, recording):
    from store.replay import replay

    conf, _, session = fleet
    path, msgs = recording
    got = Collector()
    sub = session.declare_subscriber(keys.robot_all(conf.site, "r9"), got)
    try:
        with client(conf) as c:
            replay(c, path, conf.site, rate=None, as_robot="r9", wait_subscribers_s=10)
        got.wait_for(len(msgs))
    finally:
        sub.undeclare()
    assert len(got.samples) == len(msgs)
    back = []
    for key, data, att, _ in got.samples:
        info = keys.parse(key)
        msg = messages.decode(data, Frame if info.subject == "image" else PoseMsg)
        assert info.robot_id == msg.robot_id == att.source == "r9"
        back.append(msgspec.structs.replace(msg, robot_id="r1"))
    key_of = {Frame: 0, PoseMsg: 1}
    assert sorted(back, key=lambda m: (key_of[type(m)], m.seq)) == sorted(msgs, key=lambda m: (key_of[type(m)], m.seq))


def test_replay_loop_keeps_stamps_increasing(fleet, recording):
    from store.replay import replay

    conf, _, session = fleet
    path, msgs = recording
    got = Collector()
    stop = threading.Event()
    sub = session.declare_subscriber(keys.pose(conf.site, "r1"), got)
    n_poses = sum(isinstance(m, PoseMsg) for m in msgs)

    def stop_after_two_passes() -> None:
        got.wait_for(2 * n_poses, timeout=20)
        stop.set()

    watcher = threading.Thread(target=stop_after_two_passes)
    watcher.start()
    try:
        with client(conf) as c:
            replay(c, path, conf.site, rate=None, loop=True, stop_event=stop, wait_subscribers_s=10)
    finally:
        stop.set()
        watcher.join()
        sub.undeclare()
    stamps = [messages.decode(d, PoseMsg).stamp for _, d, _, _ in got.samples]
    assert len(stamps) >= 2 * n_poses
    assert np.all(np.diff(stamps) > 0)


@pytest.mark.parametrize("content, message", [(None, "does not exist"), (b"garbage", "not an MCAP file")])
def test_replay_of_a_bad_file_is_a_clear_error(tmp_path, capsys, dead_endpoint, content, message):
    from fleetwatch.cli import main

    cfg_path = write_config(tmp_path, dead_endpoint)
    path = tmp_path / "bad.mcap"
    if content is not None:
        path.write_bytes(content)
    # no router is running: the file is checked before the bus is joined
    assert main(["replay", str(path), "--config", str(cfg_path)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_sigkilled_recorder_keeps_what_it_had_flushed(fleet, tmp_path):
    import zenoh

    conf, cfg_path, session = fleet
    out = tmp_path / "killed.mcap"
    proc = subprocess.Popen([*FLEETWATCH, "store", "record", "--robot", "r1", "--out", str(out),
                             "--config", str(cfg_path)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    pub = session.declare_publisher(keys.pose(conf.site, "r1"), congestion_control=zenoh.CongestionControl.BLOCK)
    sent = []
    try:
        _wait_matching([pub])
        for i in range(60):  # 1.5 s of poses: the recorder flushes at least once a second
            data = messages.encode(PoseMsg("r1", 50.0 + i * 0.025, i, Pose((float(i), 0.0, 0.0))))
            pub.put(data)
            sent.append(data)
            time.sleep(0.025)
        wait_until(lambda: len(_recorded(out)) >= 40, 15, "the recorder's flushes")
        proc.kill()  # SIGKILL: no chance to write the summary
        proc.wait(10)
    finally:
        pub.undeclare()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    back = [r.data for r in mcap_io.read_raw(out)]
    assert len(back) >= 40 and back == sent[:len(back)]  # an intact prefix of what was published
    assert mcap_io.read_camera_info(out)  # written and flushed before the first message


def test_record_anomalies_writes_reports_with_annotations(fleet, tmp_path):
    import zenoh
    from mcap.reader import make_reader

    from fleet.report import Region, Report
    from store.record import record_anomalies

    conf, _, session = fleet
    out = tmp_path / "anomalies.mcap"
    report = messages.AnomalyReport(
        "r1", "front", 50.2, 1, "det0",
        Report("ok", regions=[Region(kind="added", source="cluster", bbox=(5, 6, 40, 50), score=0.8)]),
        query_jpeg=_jpeg(1))
    stop = threading.Event()
    with client(conf) as c, mcap_io.RunWriter(out) as writer:
        counts: dict = {}
        worker = threading.Thread(target=lambda: counts.update(r=record_anomalies(c, writer, conf.site, stop)))
        worker.start()
        pub = session.declare_publisher(keys.anomalies(conf.site, "r1", "front"),
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        try:
            _wait_matching([pub])
            pub.put(b"garbage")
            pub.put(messages.encode(report))
            wait_until(lambda: writer.counts["report"] >= 1, 10, "the report to be written")
        finally:
            stop.set()
            worker.join(10)
            pub.undeclare()
    assert counts["r"].reports == 1 and counts["r"].bad == 1
    assert list(mcap_io.read_messages(out)) == [report]
    with open(out, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert {mcap_io.annotations_topic("r1", "front"), mcap_io.image_topic("r1", "front")} <= topics


def test_record_stops_after_its_duration(fleet, tmp_path):
    from store.record import record

    conf, _, _ = fleet
    t = time.monotonic()
    counts = record(conf, "r1", tmp_path / "empty.mcap", duration=0.5)
    assert time.monotonic() - t < 5 and counts.frames == counts.poses == 0
    assert mcap_io.read_camera_info(tmp_path / "empty.mcap")  # a complete, closed file
