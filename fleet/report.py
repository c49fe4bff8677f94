"""The typed result of comparing one query frame with its reference: what every consumer reads.

A region says two things, in two fields with one vocabulary across reports, the monitor, ground truth and
docs: ``kind`` is **what changed** in the world (``added``: something is there that the reference did
not show; ``missing``: something the reference showed is gone) and ``source`` is **how it was found**.
Message schema 1 had one field for both (``segment`` | ``cluster`` | ``missing``); ``RegionV1.upgrade``
reads those (``fleet.messages.decode`` does it for every v1 ``AnomalyReport``).
"""

from __future__ import annotations

import re
from typing import Any, Literal, get_args

import msgspec

RegionKind = Literal["added", "missing"]
"""What changed: ``added`` (in the query, not in the reference) or ``missing`` (in the reference, gone)."""
RegionSource = Literal["segment", "cluster", "change", "unknown"]
"""How the region was found: ``segment`` (an instance whose keypoints are mostly unmatched — the paper's
rule), ``cluster`` (a DBSCAN cluster of unmatched keypoints), ``change`` (a component of the dense
photometric change map), ``unknown`` (a schema-1 ``missing`` region: v1 did not say)."""
KINDS: tuple[str, ...] = get_args(RegionKind)
SOURCES: tuple[str, ...] = get_args(RegionSource)
Status = Literal["ok", "cannot_compare"]


class Region(msgspec.Struct, frozen=True, kw_only=True):
    """One anomalous region in *query* image coordinates (a missing one is mapped into the query frame).

    Keyword-only, so that no call written for the one-field vocabulary of schema 1 can silently put a
    box where the source belongs.
    """

    kind: RegionKind
    source: RegionSource
    bbox: tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive), query pixels
    score: float  # in [0, 1], higher = more certain
    polygon: list[tuple[int, int]] = []  # outline, query pixels
    label: str | None = None  # class name where the segmenter gives one (e.g. COCO)
    n_matched: int = 0
    n_unmatched: int = 0


class RegionV1(msgspec.Struct, frozen=True):
    """A region as schema-1 messages carry it: ``kind`` was ``segment`` | ``cluster`` | ``missing``."""

    kind: Literal["segment", "cluster", "missing"]
    bbox: tuple[int, int, int, int]
    score: float
    polygon: list[tuple[int, int]] = []
    label: str | None = None
    n_matched: int = 0
    n_unmatched: int = 0

    def upgrade(self) -> Region:
        """``segment`` / ``cluster`` → kind ``added`` found by that source; ``missing`` → ``missing``, source
        ``unknown`` (v1 did not record whether a cluster or the change map found it)."""
        kind, source = ("missing", "unknown") if self.kind == "missing" else ("added", self.kind)
        return Region(kind=kind, source=source, bbox=self.bbox, score=self.score, polygon=self.polygon,
                      label=self.label, n_matched=self.n_matched, n_unmatched=self.n_unmatched)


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
    # changes this comparison could not tell from "not seen": every test held but its reference's view of
    # their surroundings; not anomalies. The multi-reference confirmation reports one when the next reference
    # by pose finds it too (``detector.compare.confirm``), and sends none on (a published report has none)
    unseen: list[Region] = []

    @property
    def anomalous(self) -> bool:
        return self.status == "ok" and bool(self.regions)

    def to_json(self) -> bytes:
        return msgspec.json.encode(self)


class ReportV1(Report):
    """A schema-1 report: the same fields, with schema-1 regions."""

    regions: list[RegionV1] = []

    def upgrade(self) -> Report:
        fields = {f: getattr(self, f) for f in self.__struct_fields__ if f != "regions"}
        return Report(**fields, regions=[r.upgrade() for r in self.regions])


def cannot_compare(reason: str, **fields: Any) -> Report:
    """A report that says why no comparison was possible — never a silent "no anomaly"."""
    return Report(status="cannot_compare", reason=reason, **fields)


def reason_class(reason: str) -> str:
    """A reason with its numbers replaced by ``n`` ("too few matches (8 < 12)" → "(n < n)"), to group them."""
    return re.sub(r"(?<![\w.])\d+(\.\d+)?(e[+-]?\d+)?(?![\w.])", "n", reason)
