"""The source interface: one time-ordered stream of a robot's poses and images, whoever produces it.

Source strings (``kind:argument[:key=value]...``)::

    sim:SITE[:seed=N][:kind=reference|query][:run=N][:path=main|second][:frames=N|:duration=S]
        [:nuisances=none|mild|hard][:changes=none]           the simulator (``agents.sim``)
    folder:RUN_DIR[:camera=NAME]                             a run directory (docs/dataset.md)
    camera:INDEX|URL|VIDEO[:poses=TUM_FILE][:camera=NAME]    a camera or video file (cv2.VideoCapture)
    mcap:FILE.mcap[:robot=ID]                                a fleetwatch recording (``store``)
    rosbag:BAG[:image_topic=T][:pose_topic=T][:camera_info_topic=T][:base_frame=F][:map_frame=F][:camera=NAME]
                                                             a ROS 1 or ROS 2 bag (``agents.rosbag``)
    ros2:IMAGE_TOPIC:pose_topic=T[:camera_info_topic=T][:base_frame=F][:map_frame=F][:camera=NAME][:domain=N]
        [:keys=rmw_zenoh|bridge]
                                                             a live rmw_zenoh robot (``agents.ros2_live``)

Every source yields ``PoseEvent`` and ``ImageEvent`` in stamp order, stamps in the *source's* clock
(seconds). Why one stream rather than two iterators: poses (lidar odometry, ~20 Hz) and frames (~5 Hz)
must interleave exactly as they happened, or a detector interpolating the camera pose would see a frame
before the poses that bracket it.

Why here, in the contract: the agent publishes sources, the store writes them to MCAP, and the simulator
and the MCAP reader are sources that live in different packages. Each depends on this interface, never on
the others; the composition root (``fleetwatch.sources``) knows them all and opens a source string.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from fleet import images
from fleet.geometry import CameraModel, Pose
from fleet.messages import Frame

KINDS = ("sim", "folder", "camera", "mcap", "rosbag", "ros2")
OPTIONS: dict[str, tuple[str, ...]] = {
    "sim": ("seed", "kind", "run", "path", "frames", "duration", "nuisances", "changes"),
    "folder": ("camera",),
    "camera": ("poses", "camera"),
    "mcap": ("robot",),
    "rosbag": ("image_topic", "pose_topic", "camera_info_topic", "base_frame", "map_frame", "camera"),
    "ros2": ("pose_topic", "camera_info_topic", "base_frame", "map_frame", "camera", "domain", "keys"),
}
"""The options each kind of source string accepts (anything else is an error naming the valid ones)."""

CameraSpec = tuple[CameraModel, Pose, float]
"""What a robot's configuration says about one camera: intrinsics, extrinsics (base → camera), rate (Hz)."""


class SourceError(ValueError):
    """A source string or source that cannot be used; the message says what is wrong and what is valid."""


@dataclass(frozen=True)
class PoseEvent:
    """A pose of the robot base in the map at ``stamp`` (source clock, seconds)."""

    stamp: float
    pose: Pose


@dataclass(frozen=True, eq=False)
class ImageEvent:
    """One camera image: either decoded (``image``, BGR uint8 H×W×3) or already encoded (``data``)."""

    stamp: float
    camera: str
    image: np.ndarray | None = None
    encoding: str | None = None  # of ``data``: jpeg | png | raw
    data: bytes | None = None
    width: int = 0
    height: int = 0

    def bgr(self) -> np.ndarray:
        """The image as BGR uint8, decoding ``data`` if needed (``SourceError`` when it does not decode)."""
        if self.image is not None:
            return self.image
        try:
            return images.decode(self.data or b"", self.encoding or "", self.width, self.height)
        except images.ImageError as e:
            raise SourceError(f"frame of camera {self.camera!r} at {self.stamp:.3f}: {e}") from e


Event = PoseEvent | ImageEvent


@dataclass
class SourceSpec:
    kind: str
    arg: str
    options: dict[str, str] = field(default_factory=dict)


_OPTION = re.compile(r"^[A-Za-z_]+=")


def parse_source(spec: str) -> SourceSpec:
    """Split ``kind:arg[:k=v]...``; trailing ``k=v`` chunks are options (so URLs with ``:`` survive)."""
    kind, sep, rest = str(spec).partition(":")
    if not sep or kind not in KINDS or not rest:
        raise SourceError(
            f"source {spec!r}: expected KIND:ARG with KIND one of {', '.join(KINDS)} "
            "(e.g. sim:office:seed=1, folder:runs/ref, camera:0, mcap:run.mcap, rosbag:bag_dir)"
        )
    chunks = rest.split(":")
    options: dict[str, str] = {}
    while len(chunks) > 1 and _OPTION.match(chunks[-1]):
        k, _, v = chunks.pop().partition("=")
        if k not in OPTIONS[kind]:
            raise SourceError(f"source {spec!r}: unknown option {k!r} for {kind} (valid: {', '.join(OPTIONS[kind])})")
        options[k] = v
    arg = ":".join(chunks)
    if not arg:
        raise SourceError(f"source {spec!r}: missing the {kind} argument")
    return SourceSpec(kind, arg, options)


class Source:
    """A stream of events. ``cameras`` maps camera name → (intrinsics, extrinsics) where the source knows
    them (else the agent takes them from ``fleet.toml``). ``live``: events arrive in real time and cannot
    be replayed (a camera), so the agent must not loop it."""

    live = False

    def __init__(self, spec: str) -> None:
        self.spec = spec
        self.cameras: dict[str, tuple[CameraModel, Pose]] = {}

    def events(self) -> Iterator[Event]:
        """One pass over the source, in stamp order; call again to loop (non-live sources)."""
        raise NotImplementedError

    def close(self) -> None:
        """Release devices and files."""

    def __enter__(self) -> Source:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def make_frame(ev: ImageEvent, robot_id: str, camera: str, seq: int, stamp: float, *, encoding: str = "jpeg",
               jpeg_quality: int = 90, png_compression: int = 1) -> Frame:
    """The wire ``Frame`` of an image event; already-encoded data in the wanted encoding is passed as is,
    so the detector sees the robot's own bytes (``ValueError`` for an image that cannot be encoded)."""
    if ev.data is not None and ev.encoding == encoding:
        w, h = ev.width, ev.height
        if (w <= 0 or h <= 0) and encoding != "raw":  # size unknown to the source: read from the header
            w, h = images.check(ev.data, encoding)
        frame = Frame(robot_id, camera, stamp, seq, ev.encoding, w, h, ev.data)
        images.check_frame(frame)  # header only: a bomb in a bag is refused here, never published
        return frame
    img = ev.bgr()
    data = images.encode(img, encoding, jpeg_quality=jpeg_quality, png_compression=png_compression)
    return Frame(robot_id, camera, stamp, seq, encoding, int(img.shape[1]), int(img.shape[0]), data)
