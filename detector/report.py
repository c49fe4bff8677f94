"""The typed result of comparing one query frame with its reference: what every consumer reads."""

from __future__ import annotations

import re
from typing import Literal

import msgspec

RegionKind = Literal["segment", "cluster", "missing"]
Status = Literal["ok", "cannot_compare"]


class Region(msgspec.Struct, frozen=True):
    """One anomalous region in *query* image coordinates.

    ``kind``: ``segment`` (an instance whose keypoints are mostly unmatched — the paper's rule),
    ``cluster`` (a DBSCAN cluster of leftover unmatched query points), ``missing`` (something in the
    reference that is gone in the query — the symmetric pass, mapped into the query frame).
    """

    kind: RegionKind
    bbox: tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive), query pixels
    score: float  # in [0, 1], higher = more certain
    polygon: list[tuple[int, int]] = []  # outline, query pixels
    label: str | None = None  # class name where the segmenter gives one (e.g. COCO)
    n_matched: int = 0
    n_unmatched: int = 0


class Report(msgspec.Struct):
    """Comparison of one query frame against one reference frame."""

    status: Status
    reason: str = ""  # why ``cannot_compare``; empty when ok
    regions: list[Region] = []
    overlap: list[tuple[int, int]] = []  # overlap polygon in query pixels
    delta: float = 0.0  # match threshold Δ used
    backend: str = ""
    image_size: tuple[int, int] = (0, 0)  # query (width, height)
    n_query_keypoints: int = 0
    n_ref_keypoints: int = 0
    n_matches: int = 0
    n_inliers: int = 0
    timings_ms: dict[str, float] = {}

    @property
    def anomalous(self) -> bool:
        return self.status == "ok" and bool(self.regions)

    def to_json(self) -> bytes:
        return msgspec.json.encode(self)


def cannot_compare(reason: str, **fields) -> Report:
    """A report that says why no comparison was possible — never a silent "no anomaly"."""
    return Report(status="cannot_compare", reason=reason, **fields)


def reason_class(reason: str) -> str:
    """A reason with its numbers replaced by ``n`` ("too few matches (8 < 12)" → "(n < n)"), to group them."""
    return re.sub(r"(?<![\w.])\d+(\.\d+)?(e[+-]?\d+)?(?![\w.])", "n", reason)
