"""The robot agent as a user runs it: a real ``fleetwatch agent`` process publishing into a router that
this test process opens, and a subscriber here checking keys, attachments and payloads."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import wait_until

from fleet import config, keys, messages
from fleet.geometry import read_tum
from fleet.messages import Frame, PoseMsg
from fleet.source import SourceError

W, H = 160, 120
FLEETWATCH = [sys.executable, "-m", "fleetwatch"]


def make_run(root: Path, n_frames: int = 8, frame_hz: float = 5.0, pose_hz: float = 20.0) -> Path:
    """A run directory (docs/dataset.md) with textured JPEG frames and a straight-line TUM trajectory."""
    run = root / "run"
    (run / "frames").mkdir(parents=True)
    (run / "camera.toml").write_text(
        f'[camera]\nname = "front"\nwidth = {W}\nheight = {H}\nfx = 100.0\nfy = 100.0\ncx = 80.0\ncy = 60.0\n'
        "[extrinsics]\nposition = [0.2, 0.0, 1.2]\norientation = [-0.5, 0.5, -0.5, 0.5]\n")
    rng = np.random.default_rng(0)
    lines = []
    for i in range(n_frames):
        img = cv2.GaussianBlur(rng.integers(0, 255, (H, W, 3), dtype=np.uint8), (5, 5), 0)
        cv2.imwrite(str(run / "frames" / f"{i:06d}.jpg"), img)
        lines.append(f"{10.0 + i / frame_hz + 0.01:.6f} frames/{i:06d}.jpg")
    (run / "frames.txt").write_text("\n".join(lines) + "\n")
    n_poses = int(n_frames / frame_hz * pose_hz) + 2
    (run / "poses.txt").write_text("".join(
        f"{10.0 + i / pose_hz:.6f} {0.05 * i:.6f} 0 0 0 0 0 1\n" for i in range(n_poses)))
    return run


def write_config(root: Path, endpoint: str) -> Path:
    path = root / "fleet.toml"
    path.write_text(
        f'site = "t"\n[bus]\nmode = "router"\nlisten = ["{endpoint}"]\n'
        '[[robots]]\nrobot_id = "r1"\npose_rate_hz = 20.0\n  [[robots.cameras]]\n  name = "front"\n  rate_hz = 5.0\n'
        f"  intrinsics = {{ width = {W}, height = {H}, fx = 100.0, fy = 100.0, cx = 80.0, cy = 60.0 }}\n")
    return path


class Collector:
    """Subscriber callback: every sample's key, payload bytes, attachment and arrival time."""

    def __init__(self) -> None:
        self.samples: list[tuple[str, bytes, messages.Attachment | None, float]] = []
        self.lock = threading.Lock()

    def __call__(self, sample) -> None:
        att = messages.read_attachment(sample.attachment.to_bytes() if sample.attachment is not None else None)
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes(), att, time.monotonic()))

    def of(self, subject: str) -> list:
        with self.lock:
            return [s for s in self.samples if keys.parse(s[0]).subject == subject]


@pytest.fixture
def fleet(tmp_path, router):
    """The test process is the router (no zenohd here); agents join it as clients."""
    cfg_path = write_config(tmp_path, router.endpoint)
    yield config.load(cfg_path), cfg_path, router.session


def _agent(cfg_path: Path, source: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([*FLEETWATCH, "agent", "--robot", "r1", "--source", source, "--config", str(cfg_path),
                             *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _finish(proc: subprocess.Popen, timeout: float = 30.0) -> tuple[int, str]:
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        pytest.fail(f"agent did not finish in {timeout} s: {err}")
    return proc.returncode, err


def test_agent_publishes_frames_and_poses(fleet, tmp_path):
    conf, cfg_path, session = fleet
    run = make_run(tmp_path)
    got = Collector()
    sub = session.declare_subscriber(keys.robot_all(conf.site, "r1"), got)
    try:
        t0 = time.time()
        rc, err = _finish(_agent(cfg_path, f"folder:{run}", "--rate-scale", "4", "--wait-subscribers", "10"))
        src_poses = read_tum(run / "poses.txt")
        wait_until(lambda: len(got.of("image")) >= 8 and len(got.of("pose")) >= len(src_poses), 10,
                   "the last samples in flight")
    finally:
        sub.undeclare()
    assert rc == 0, err
    frames = got.of("image")
    poses = got.of("pose")
    assert len(frames) == 8 and len(poses) == len(src_poses)
    for key, data, att, _ in frames:
        assert key == keys.image(conf.site, "r1", "front")
        f = messages.decode(data, Frame)
        assert (f.robot_id, f.camera, f.encoding, f.width, f.height) == ("r1", "front", "jpeg", W, H)
        assert att is not None and att.seq == f.seq and att.source == "r1"
        # JPEG files pass through untouched: the detector sees the robot's own bytes
        assert f.data == (run / "frames" / f"{f.seq:06d}.jpg").read_bytes()
    assert [messages.decode(d, Frame).seq for _, d, _, _ in frames] == list(range(8))
    decoded = [messages.decode(d, PoseMsg) for _, d, _, _ in poses]
    assert [p.pose.position for p in decoded] == [p.pose.position for p in src_poses]
    assert [a.seq for _, _, a, _ in poses] == list(range(len(src_poses)))
    # restamped onto the wall clock, source intervals scaled by --rate-scale
    stamps = np.array([p.stamp for p in decoded])
    assert t0 - 1 < stamps[0] < time.time()
    src = np.array([p.stamp for p in src_poses])
    np.testing.assert_allclose(np.diff(stamps), np.diff(src) / 4, atol=1e-6)


def test_agent_encodes_raw_and_png_in_process(fleet, tmp_path):
    from agents.agent import main

    conf, _, session = fleet
    run = make_run(tmp_path, n_frames=2)
    first = cv2.imread(str(run / "frames" / "000000.jpg"))
    for encoding in ("raw", "png"):
        got = Collector()
        sub = session.declare_subscriber(keys.image(conf.site, "r1", "front"), got)
        try:
            counts = main(conf, "r1", f"folder:{run}", agent_conf={
                "encoding": encoding, "rate_scale": 50.0, "wait_subscribers_s": 5.0})
            wait_until(lambda got=got: len(got.samples) >= 2, 10, "both frames")
        finally:
            sub.undeclare()
        assert counts.frames == 2 and len(got.samples) == 2
        f = messages.decode(got.samples[0][1], Frame)
        assert f.encoding == encoding
        img = (np.frombuffer(f.data, np.uint8).reshape(H, W, 3) if encoding == "raw"
               else cv2.imdecode(np.frombuffer(f.data, np.uint8), cv2.IMREAD_COLOR))
        np.testing.assert_array_equal(img, first)  # raw and PNG are lossless


def test_liveliness_token_follows_the_agent_process(fleet, tmp_path):
    conf, cfg_path, session = fleet
    run = make_run(tmp_path, n_frames=3)
    events: list[str] = []
    alive = threading.Event()
    gone = threading.Event()

    def on_token(sample) -> None:
        events.append(f"{sample.kind}:{sample.key_expr}")
        (alive if str(sample.kind).endswith("PUT") else gone).set()

    got = Collector()
    sub = session.liveliness().declare_subscriber(keys.all_robots_alive(conf.site), on_token, history=True)
    frames_sub = session.declare_subscriber(keys.image(conf.site, "r1", "front"), got)
    try:
        proc = _agent(cfg_path, f"folder:{run}", "--loop", "--rate-scale", "4")
        assert alive.wait(20), "no liveliness token from the agent"
        end = time.monotonic() + 20
        while len(got.samples) < 7 and time.monotonic() < end:  # into the third pass of a 3-frame run
            time.sleep(0.05)
        assert not gone.is_set() and proc.poll() is None
        proc.send_signal(signal.SIGTERM)  # graceful: leaves its `with` blocks, undeclares
        rc, err = _finish(proc)
        assert gone.wait(10), events
    finally:
        frames_sub.undeclare()
        sub.undeclare()
    assert rc == 0, err
    assert events[0].endswith(keys.robot_alive(conf.site, "r1"))
    frames = [messages.decode(d, Frame) for _, d, _, _ in got.samples]
    assert len(frames) >= 7  # a looped source keeps publishing, with seq and stamps still increasing
    assert [f.seq for f in frames] == list(range(len(frames)))
    assert np.all(np.diff([f.stamp for f in frames]) > 0)


@pytest.mark.parametrize("source, message", [
    ("bogus:thing", "expected KIND:ARG"),
    ("folder:/nonexistent/run", "run directory is missing"),
    ("mcap:/nonexistent/run.mcap", "does not exist"),
    ("sim:office:colour=red", "unknown option 'colour'"),
])
def test_bad_source_is_a_clear_error(tmp_path, capsys, dead_endpoint, source, message):
    from fleetwatch.cli import main  # the console script's own entry point, in-process: no bus is reached

    cfg_path = write_config(tmp_path, dead_endpoint)
    assert main(["agent", "--robot", "r1", "--source", source, "--config", str(cfg_path)]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_unknown_robot_is_a_config_error(tmp_path, capsys, dead_endpoint):
    from fleetwatch.cli import main

    cfg_path = write_config(tmp_path, dead_endpoint)
    assert main(["agent", "--robot", "nobody", "--source", "camera:0", "--config", str(cfg_path)]) == 2
    assert "'nobody' is not in the config" in capsys.readouterr().err


def test_video_file_source_is_throttled_to_the_camera_rate(fleet, tmp_path):
    from agents.agent import main

    conf, _, session = fleet
    video = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (W, H))
    assert writer.isOpened()
    for i in range(10):  # 1 s of video at 10 fps: grey levels 0, 25, 50, ...
        writer.write(np.full((H, W, 3), i * 25, np.uint8))
    writer.release()
    got = Collector()
    sub = session.declare_subscriber(keys.image(conf.site, "r1", "front"), got)
    try:
        counts = main(conf, "r1", f"camera:{video}", agent_conf={"rate_scale": 5.0, "wait_subscribers_s": 5.0})
        wait_until(lambda: len(got.samples) >= counts.frames, 10, "the frames in flight")
    finally:
        sub.undeclare()
    frames = [messages.decode(d, Frame) for _, d, _, _ in got.samples]
    # the camera is configured at 5 Hz: every second video frame is sent
    assert counts.frames == len(frames) == 5 and counts.skipped == 5
    levels = [int(cv2.imdecode(np.frombuffer(f.data, np.uint8), cv2.IMREAD_GRAYSCALE).mean()) for f in frames]
    assert all(abs(lv - 50 * i) <= 3 for i, lv in enumerate(levels)), levels
    np.testing.assert_allclose(np.diff([f.stamp for f in frames]), 0.2 / 5.0, atol=1e-6)


def test_no_router_is_a_clear_error(tmp_path, capsys, dead_endpoint):
    from fleetwatch.cli import main

    run = make_run(tmp_path, n_frames=1)
    cfg_path = write_config(tmp_path, dead_endpoint)  # nobody listens there
    assert main(["agent", "--robot", "r1", "--source", f"folder:{run}", "--config", str(cfg_path)]) == 1
    assert "cannot join the bus" in capsys.readouterr().err


def test_agent_republishes_a_recording_as_its_own_robot(fleet, tmp_path):
    from agents.agent import main
    from fleet.geometry import Pose
    from fleetwatch.sources import open_source  # recordings are the store's: the composition root opens them
    from store.mcap_io import RunWriter

    conf, _, session = fleet
    path = tmp_path / "other.mcap"
    jpegs = [cv2.imencode(".jpg", np.full((H, W, 3), 40 * i, np.uint8))[1].tobytes() for i in range(2)]
    with RunWriter(path) as w:
        for i in range(8):
            w.write_pose(PoseMsg("r7", 5.0 + i * 0.05, i, Pose((float(i), 0.0, 0.0))))
        for i in range(2):
            w.write_frame(Frame("r7", "front", 5.01 + i * 0.2, i, "jpeg", W, H, jpegs[i]))
    got = Collector()
    sub = session.declare_subscriber(keys.robot_all(conf.site, "r1"), got)
    try:
        counts = main(conf, "r1", f"mcap:{path}:robot=r7", agent_conf={"rate_scale": 10.0, "wait_subscribers_s": 5},
                      opener=open_source)
        wait_until(lambda: len(got.samples) >= 10, 10, "the samples in flight")
    finally:
        sub.undeclare()
    assert (counts.frames, counts.poses) == (2, 8) and len(got.samples) == 10
    frames = [messages.decode(d, Frame) for _, d, _, _ in got.of("image")]
    assert [f.data for f in frames] == jpegs  # passed through (header checked, not re-encoded)
    assert all(f.robot_id == "r1" for f in frames)
    poses = [messages.decode(d, PoseMsg) for _, d, _, _ in got.of("pose")]
    assert [p.pose.position[0] for p in poses] == [float(i) for i in range(8)]
    with pytest.raises(SourceError, match="robot 'r1' is not in"):
        main(conf, "r1", f"mcap:{path}:robot=r1", opener=open_source)
    with pytest.raises(SourceError, match="read by the store"):  # the robot side alone does not open them
        main(conf, "r1", f"mcap:{path}:robot=r7")


def test_keys_doc_lists_every_key_of_the_key_space():
    """docs/keys.md is the written contract: every key ``fleet.keys`` builds appears in it verbatim."""
    doc = (Path(__file__).parents[1] / "docs" / "keys.md").read_text()
    names = {"site": "SITE", "robot_id": "ROBOT", "camera": "CAMERA", "detector_id": "DETECTOR"}
    for fn in (keys.image, keys.pose, keys.anomalies, keys.stats, keys.robot_alive, keys.detector_alive,
               keys.store_reference, keys.store_calibration):
        params = fn.__code__.co_varnames[:fn.__code__.co_argcount]
        key = fn(*(names[p] for p in params))
        for p, v in names.items():
            key = key.replace(v, "{" + p + "}")
        assert f"`{key}`" in doc, f"{fn.__name__}: {key} is not documented in docs/keys.md"


def test_agent_stops_after_its_duration_and_on_its_stop_event(fleet, tmp_path):
    from agents.agent import main

    conf, _, _ = fleet
    run = make_run(tmp_path, n_frames=3)
    t = time.monotonic()
    main(conf, "r1", f"folder:{run}", agent_conf={"loop": True}, duration=0.5)
    assert time.monotonic() - t < 5
    stop = threading.Event()
    threading.Timer(0.5, stop.set).start()
    t = time.monotonic()
    counts = main(conf, "r1", f"folder:{run}", agent_conf={"loop": True}, stop_event=stop)
    assert time.monotonic() - t < 5 and counts.poses > 0
