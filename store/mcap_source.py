"""``mcap:FILE[:robot=ID]``: a fleetwatch recording as a source (``fleet.source.Source``) for an agent.

It lives beside the MCAP format it reads (``store.mcap_io``); the agent reaches it only through the
source interface, and ``fleetwatch.sources.open_source`` opens it from a source string.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from fleet.messages import Frame, PoseMsg
from fleet.source import Event, ImageEvent, PoseEvent, Source, SourceError, parse_source
from store import mcap_io


class McapSource(Source):
    """A fleetwatch recording: frames keep their encoded bytes (no re-encoding when encodings agree)."""

    def __init__(self, spec: str, path: str, robot: str | None = None) -> None:
        super().__init__(spec)
        if not Path(path).is_file():
            raise SourceError(f"source {spec!r}: recording {path} does not exist")
        try:
            robots = sorted({r for kind, r, _ in mcap_io.wire_channels(path) if kind in ("pose", "frame")})
            infos = mcap_io.read_camera_info(path)
        except mcap_io.McapFormatError as e:
            raise SourceError(f"source {spec!r}: {e}") from e
        if not robots:
            raise SourceError(f"source {spec!r}: {path} holds no frames or poses")
        if robot is None:
            if len(robots) > 1:
                raise SourceError(f"source {spec!r}: {path} holds robots {robots}; pick one with :robot=ID")
            robot = robots[0]
        elif robot not in robots:
            raise SourceError(f"source {spec!r}: robot {robot!r} is not in {path} (robots: {robots})")
        self.path, self.robot = path, robot
        self.cameras = {cam: v for (r, cam), v in infos.items() if r == robot}

    def events(self) -> Iterator[Event]:
        """The recording's events; a damaged chunk ends the pass with a ``SourceError`` naming file and offset."""
        try:
            yield from self._events()
        except mcap_io.McapFormatError as e:
            raise SourceError(f"source {self.spec!r}: {e}") from e

    def _events(self) -> Iterator[Event]:
        for msg in mcap_io.read_messages(self.path, robots=[self.robot]):
            if isinstance(msg, PoseMsg):
                yield PoseEvent(msg.stamp, msg.pose)
            elif isinstance(msg, Frame):
                yield ImageEvent(msg.stamp, msg.camera, encoding=msg.encoding, data=msg.data,
                                 width=msg.width, height=msg.height)


def open_mcap(spec: str) -> McapSource:
    """Open an ``mcap:`` source string."""
    s = parse_source(spec)
    if s.kind != "mcap":
        raise SourceError(f"source {spec!r}: not an mcap: source")
    return McapSource(spec, s.arg, robot=s.options.get("robot"))
