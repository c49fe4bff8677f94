"""The wire contract: keys round-trip, messages round-trip, bad payloads are rejected clearly."""

import numpy as np
import pytest

from detector.features import Features
from detector.report import Region, Report
from fleet import keys, messages
from fleet.conf import ConfigError
from fleet.geometry import CameraModel, Pose


def test_keys_construct_and_parse():
    k = keys.image("site1", "r1", "front")
    assert k == "fleet/@v1/site1/r1/camera/front/image"
    assert keys.parse(k) == ("site1", "r1", "image", "front")
    assert keys.parse(keys.pose("s", "r2")).subject == "pose"
    info = keys.parse(keys.anomalies("s", "r2", "rear"))
    assert (info.robot_id, info.subject, info.camera) == ("r2", "anomalies", "rear")
    assert keys.parse(keys.stats("s", "r9")).robot_id == "r9"
    with pytest.raises(ValueError):
        keys.parse(keys.store_reference("s"))
    with pytest.raises(ValueError):
        keys.parse("other/thing")


@pytest.mark.parametrize("bad", ["a/b", "*", "", "r 1", "x$y", "q?"])
def test_key_chunks_are_validated(bad):
    with pytest.raises(ConfigError, match="robot_id"):
        keys.pose("site", bad)


def test_messages_round_trip_with_arrays():
    feats = Features(
        np.random.default_rng(0).random((5, 2), dtype=np.float32),
        np.ones(5, np.float32),
        np.zeros((5, 32), np.uint8),
        (640, 480),
        "orb",
    )
    report = Report(status="ok", regions=[Region("cluster", (1, 2, 30, 40), 0.9)], delta=0.5)
    msg = messages.AnomalyReport(
        robot_id="r1", camera="front", stamp=1.5, seq=7, detector_id="d0", report=report,
        camera_pose=Pose((1, 2, 3)), intrinsics=CameraModel(640, 480, 500, 500, 320, 240),
    )
    back = messages.decode(messages.encode(msg), messages.AnomalyReport)
    assert back == msg
    kf = messages.Keyframe("k1", "front", 0.0, Pose(), 0.1, 3.0, b"jpeg", feats)
    back = messages.decode(messages.encode(messages.ReferenceReply([kf], delta=0.5)), messages.ReferenceReply)
    np.testing.assert_array_equal(back.candidates[0].features.keypoints, feats.keypoints)
    assert back.candidates[0].features.descriptors.dtype == np.uint8


def test_decode_rejects_garbage_wrong_type_and_newer_schema():
    with pytest.raises(messages.MessageError, match="malformed Frame"):
        messages.decode(b"\xc1\x00garbage", messages.Frame)
    pose = messages.PoseMsg("r1", 0.0, 1, Pose())
    with pytest.raises(messages.MessageError):
        messages.decode(messages.encode(pose), messages.Frame)
    newer = messages.PoseMsg("r1", 0.0, 1, Pose(), schema=messages.SCHEMA_VERSION + 1)
    with pytest.raises(messages.MessageError, match="newer"):
        messages.decode(messages.encode(newer), messages.PoseMsg)
    with pytest.raises(messages.MessageError, match="stamp = nan is not finite"):
        messages.decode(messages.encode(messages.PoseMsg("r1", float("nan"), 1, Pose())), messages.PoseMsg)


def test_attachment_round_trip():
    a = messages.read_attachment(messages.attachment(42, "r1", stamp_ns=123))
    assert (a.seq, a.stamp_ns, a.source) == (42, 123, "r1")
    assert messages.read_attachment(b"junk") is None
    assert messages.read_attachment(None) is None
