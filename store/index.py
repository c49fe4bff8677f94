"""Moved to ``fleet.index`` (several packages pick references by pose); this alias goes in the next release."""

from fleet.index import Candidate, KeyframeIndex

__all__ = ["Candidate", "KeyframeIndex"]
