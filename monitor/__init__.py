"""The central anomaly monitor: bus reports → located incidents in SQLite → a live web page.

- ``monitor.db``: the SQLite store (WAL; never deletes or overwrites a file it cannot read).
- ``monitor.incidents``: world position of a region (ground plane / triangulation), merging into incidents,
  before/after thumbnails.
- ``monitor.server``: the bus subscribers, the JSON + SSE HTTP API, the page, ``fleetwatch monitor``.
"""
