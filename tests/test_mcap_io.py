"""The MCAP run format: what is written reads back exactly, Foxglove sees its own schemas, and a
writer killed with SIGKILL leaves a file readable up to its last complete chunk."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import textwrap

import pytest
from mcap.reader import make_reader

from fleet.geometry import CameraModel, Pose
from fleet.messages import AnomalyReport, Frame, PoseMsg
from fleet.report import Region, Report
from store import mcap_io

MODEL = CameraModel(160, 120, 100.0, 100.0, 80.0, 60.0)
EXT = Pose((0.2, 0.0, 1.2), (-0.5, 0.5, -0.5, 0.5))


def _run_messages(robot: str = "r1", n_frames: int = 6) -> list:
    msgs: list = []
    for i in range(n_frames * 4):
        msgs.append(PoseMsg(robot, 100.0 + i * 0.05, i, Pose((0.1 * i, 0.0, 0.0))))
    for i in range(n_frames):
        msgs.append(Frame(robot, "front", 100.0 + i * 0.2 + 0.01, i, "jpeg", 160, 120, bytes([i]) * 3000))
    return msgs


def _report(stamp: float = 100.33) -> AnomalyReport:
    region = Region(kind="added", source="segment", bbox=(10, 20, 50, 60), score=0.9,
                    polygon=[(10, 20), (50, 20), (30, 60)], label="box")
    return AnomalyReport("r1", "front", stamp, 1, "det0", Report("ok", regions=[region], image_size=(160, 120)),
                         query_jpeg=b"\xff\xd8query", reference_jpeg=b"\xff\xd8ref")


def test_roundtrip_in_log_time_order(tmp_path):
    path = tmp_path / "run.mcap"
    msgs = _run_messages() + _run_messages("r2", 2)
    with mcap_io.RunWriter(path) as w:
        w.write_camera_info("r1", "front", MODEL, EXT)
        for m in msgs:
            w.write(m)
        w.write_report(_report())
    back = list(mcap_io.read_messages(path))
    expected = sorted(msgs + [_report()], key=lambda m: m.stamp)
    assert back == expected  # struct equality: every field, bytes included
    assert [m.stamp for m in back] == sorted(m.stamp for m in back)
    only_r2 = list(mcap_io.read_messages(path, robots=["r2"]))
    assert only_r2 and all(m.robot_id == "r2" for m in only_r2)
    assert mcap_io.read_camera_info(path) == {("r1", "front"): (MODEL, EXT)}


def test_wire_bytes_are_kept_exactly(tmp_path):
    path = tmp_path / "run.mcap"
    from fleet import messages

    frame = _run_messages(n_frames=1)[-1]
    data = messages.encode(frame)
    with mcap_io.RunWriter(path) as w:
        w.write_frame(frame, data)
    (raw,) = list(mcap_io.read_raw(path))
    assert raw.data == data and (raw.kind, raw.robot_id, raw.camera) == ("frame", "r1", "front")


def test_foxglove_views_use_foxglove_schemas_and_frame_stamps(tmp_path):
    path = tmp_path / "run.mcap"
    with mcap_io.RunWriter(path) as w:
        w.write_camera_info("r1", "front", MODEL, EXT)
        for m in _run_messages(n_frames=2):
            w.write(m)
        w.write_report(_report())
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        schemas = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values() if c.schema_id}
        assert schemas[mcap_io.image_topic("r1", "front")] == "foxglove.CompressedImage"
        assert schemas[mcap_io.pose_topic("r1")] == "foxglove.PoseInFrame"
        assert schemas[mcap_io.annotations_topic("r1", "front")] == "foxglove.ImageAnnotations"
        assert schemas[mcap_io.calibration_topic("r1", "front")] == "foxglove.CameraCalibration"
        wire = [c for c in summary.channels.values() if c.topic.startswith("/fleetwatch/")]
        assert wire and all(c.message_encoding == "msgpack" for c in wire)
        (_, _, msg), = reader.iter_messages(topics=[mcap_io.annotations_topic("r1", "front")])
    # the schemas embedded in the file are complete: a generic protobuf reader decodes every view
    from mcap_protobuf.decoder import DecoderFactory

    with open(path, "rb") as f:
        views = list(schemas)
        decoded = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=views))
    assert len(decoded) == 2 + 8 + 1 + 1 + 2  # images, poses, annotations, calibration, query+reference
    assert {type(m).__name__ for _, _, _, m in decoded} >= {"CompressedImage", "PoseInFrame", "ImageAnnotations"}
    ann = ImageAnnotations.FromString(msg.data)
    assert msg.log_time == round(100.33 * 1e9)
    assert ann.points[0].timestamp.ToNanoseconds() == round(100.33 * 1e9)
    assert [(p.x, p.y) for p in ann.points[0].points] == [(10, 20), (50, 20), (30, 60)]
    assert "box" in ann.texts[0].text


def test_raw_frames_get_a_raw_image_view(tmp_path):
    path = tmp_path / "raw.mcap"
    with mcap_io.RunWriter(path) as w:
        w.write_frame(Frame("r1", "front", 1.0, 0, "raw", 4, 2, bytes(24)))
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    names = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values() if c.schema_id}
    assert names == {mcap_io.image_topic("r1", "front", raw=True): "foxglove.RawImage"}


def test_wire_only_files_hold_no_views_and_read_back_the_same(tmp_path):
    path = tmp_path / "wire.mcap"
    msgs = _run_messages(n_frames=2)
    with mcap_io.RunWriter(path, views=False) as w:
        for m in msgs:
            w.write(m)
        w.write_report(_report())
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert all(c.topic.startswith("/fleetwatch/") for c in summary.channels.values())
    assert list(mcap_io.read_messages(path)) == sorted(msgs + [_report()], key=lambda m: m.stamp)


def test_not_an_mcap_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"this is not an mcap file at all")
    with pytest.raises(mcap_io.McapFormatError, match="not an MCAP file"):
        list(mcap_io.read_messages(bad))
    with pytest.raises(mcap_io.McapFormatError, match="cannot open"):
        list(mcap_io.read_messages(tmp_path / "missing.mcap"))


_KILLED_WRITER = textwrap.dedent("""
    import sys, time
    from fleet.geometry import Pose
    from fleet.messages import Frame, PoseMsg
    from store.mcap_io import RunWriter
    w = RunWriter(sys.argv[1], chunk_size=20_000, flush_s=0.05)
    i = 0
    while True:
        w.write_pose(PoseMsg("r1", 10.0 + i * 0.01, i, Pose((float(i), 0.0, 0.0))))
        w.write_frame(Frame("r1", "front", 10.0 + i * 0.01, i, "jpeg", 160, 120, bytes([i % 256]) * 5000))
        if i % 10 == 9:
            w.flush()
            print(i + 1, flush=True)   # pairs known to be on disk
        i += 1
        time.sleep(0.002)
""")


def test_sigkilled_writer_leaves_a_readable_prefix(tmp_path, caplog):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_WRITER, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        flushed = 0
        while flushed < 60:
            line = proc.stdout.readline()
            assert line, "writer died early"
            flushed = int(line)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL
    with caplog.at_level(logging.WARNING, logger="store.mcap_io"):
        back = list(mcap_io.read_messages(path))
    assert "incomplete recording" in caplog.text
    frames = [m for m in back if isinstance(m, Frame)]
    poses = [m for m in back if isinstance(m, PoseMsg)]
    assert len(frames) >= flushed and len(poses) >= flushed
    # a prefix: nothing missing before the cut, every payload intact
    assert [f.seq for f in frames] == list(range(len(frames)))
    assert all(f.data == bytes([f.seq % 256]) * 5000 for f in frames)
    assert [p.seq for p in poses] == list(range(len(poses)))


def test_store_export_writes_a_sim_run_as_the_agent_would_publish_it(tmp_path, capsys):
    from agents import sim
    from fleetwatch.cli import main

    cfg = tmp_path / "fleet.toml"
    cfg.write_text(
        'site = "t"\n[[robots]]\nrobot_id = "r1"\npose_rate_hz = 20.0\n  [[robots.cameras]]\n  name = "front"\n'
        "  intrinsics = { width = 160, height = 120, fx = 125.0, fy = 125.0, cx = 80.0, cy = 60.0 }\n"
        "  extrinsics = { position = [0.2, 0.0, 1.2], orientation = [-0.5, 0.5, -0.5, 0.5] }\n")
    out = tmp_path / "clean.mcap"
    argv = ["store", "export", "--site", "office", "--seed", "1", "--robot", "r1", "--frames", "3",
            "--out", str(out), "--config", str(cfg)]
    assert main(argv) == 0, capsys.readouterr().err
    model = CameraModel(160, 120, 125.0, 125.0, 80.0, 60.0)
    expected = sim.make_site("office", 1).run("reference", camera=model, extrinsics=EXT, n_frames=3)
    msgs = list(mcap_io.read_messages(out))
    frames = [m for m in msgs if isinstance(m, Frame)]
    poses = [m for m in msgs if isinstance(m, PoseMsg)]
    assert [f.stamp for f in frames] == list(expected.stamps)
    assert all((f.robot_id, f.camera, f.encoding, f.width, f.height) == ("r1", "front", "jpeg", 160, 120)
               for f in frames)
    assert [(p.stamp, p.pose) for p in poses] == [(p.stamp, p.pose) for p in expected.poses]
    assert mcap_io.read_camera_info(out) == {("r1", "front"): (model, EXT)}
    with open(out, "rb") as f:  # nothing at t = 0 stretching Foxglove's timeline back to 1970
        log_times = [m.log_time for _, _, m in make_reader(f).iter_messages()]
    assert min(log_times) == round(min(poses[0].stamp, frames[0].stamp) * 1e9)
    assert main([*argv[:-4], "--out", str(out), "--site", "atlantis", "--config", str(cfg)]) == 2
    assert "unknown site 'atlantis'" in capsys.readouterr().err
