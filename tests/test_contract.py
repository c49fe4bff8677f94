"""The wire contract: keys round-trip, messages round-trip, bad payloads are rejected clearly."""

import numpy as np
import pytest

from detector.features import Features
from fleet import keys, messages
from fleet.conf import ConfigError
from fleet.geometry import CameraModel, Pose
from fleet.report import Region, Report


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
    region = Region(kind="added", source="cluster", bbox=(1, 2, 30, 40), score=0.9)
    report = Report(status="ok", regions=[region], delta=0.5)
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


def test_schema_1_reports_are_read_in_the_new_region_vocabulary():
    """A report from a schema-1 build (one region ``kind``) decodes as kind = what changed + source."""
    import msgspec

    old = {"type": "anomalies", "robot_id": "r1", "camera": "front", "stamp": 1.5, "seq": 7, "detector_id": "d0",
           "schema": 1, "report": {"status": "ok", "regions": [
               {"kind": k, "bbox": [1, 2, 30, 40], "score": 0.9, "label": "box" if k == "segment" else None}
               for k in ("segment", "cluster", "missing")]}}
    msg = messages.decode(msgspec.msgpack.encode(old), messages.AnomalyReport)
    assert [(r.kind, r.source) for r in msg.report.regions] == [
        ("added", "segment"), ("added", "cluster"), ("missing", "unknown")]
    assert msg.report.regions[0].label == "box" and msg.report.regions[2].bbox == (1, 2, 30, 40)
    assert (msg.robot_id, msg.seq) == ("r1", 7)
    # once read it is a current message: re-encoded, it says so and round-trips
    assert msg.schema == messages.SCHEMA_VERSION == 2
    assert messages.decode(messages.encode(msg), messages.AnomalyReport) == msg
    # a schema-2 report with an old word is malformed, not silently reinterpreted
    old["schema"] = 2
    with pytest.raises(messages.MessageError, match="kind"):
        messages.decode(msgspec.msgpack.encode(old), messages.AnomalyReport)


def test_region_fields_are_keyword_only():
    """A call written for schema 1's one-field vocabulary fails instead of putting a box in ``source``."""
    with pytest.raises(TypeError):
        Region("cluster", (1, 2, 30, 40), 0.9)  # type: ignore[misc]


def test_frame_and_image_convert_one_way_with_clear_errors():
    from fleet import images

    img = np.random.default_rng(1).integers(0, 255, (12, 16, 3), dtype=np.uint8)
    for enc in ("raw", "png"):  # lossless
        f = messages.Frame("r1", "front", 0.0, 0, enc, 16, 12, images.encode(img, enc))
        np.testing.assert_array_equal(images.frame_image(f), img)
    jpeg = images.encode(img, "jpeg")
    assert images.frame_jpeg(messages.Frame("r1", "front", 0.0, 0, "jpeg", 16, 12, jpeg)) == jpeg  # passed through
    assert images.decode(images.frame_jpeg(messages.Frame("r1", "front", 0.0, 0, "raw", 16, 12, img.tobytes())),
                         "jpeg").shape == (12, 16, 3)
    with pytest.raises(images.ImageError, match="not 16×13×3"):
        images.frame_image(messages.Frame("r1", "front", 0.0, 0, "raw", 16, 13, img.tobytes()))
    with pytest.raises(images.ImageRejected, match="header says 16×12, expected 20×12"):  # before decoding
        images.frame_image(messages.Frame("r1", "front", 0.0, 0, "png", 20, 12, images.encode(img, "png")))
    with pytest.raises(images.ImageError, match="JPEG data is corrupt"):
        images.decode(b"\xff\xd8 not a jpeg", "jpeg")
    with pytest.raises(images.ImageError, match="BGR uint8"):
        images.encode(img[:, :, 0], "jpeg")
