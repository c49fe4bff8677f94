"""Moved to ``fleet.report`` (the report is part of the bus contract); this alias goes in the next release."""

from fleet.report import Region, RegionKind, RegionSource, Report, Status, cannot_compare, reason_class

__all__ = ["Region", "RegionKind", "RegionSource", "Report", "Status", "cannot_compare", "reason_class"]
