"""The monitor's SQLite store: incidents, sightings, before/after thumbnails, frames, operator actions.

Why SQLite in WAL mode: a restart loses nothing, the HTTP threads read while the ingest thread writes,
and the file is one thing an operator can copy. One connection guarded by a lock: every statement here is
short (milliseconds), so a lock is simpler and as fast as a connection pool.

A file that is locked by another process or that is not a readable fleetwatch database is refused at
open with a ``DatabaseError`` naming the file and what to do; it is never deleted, migrated or written.

Schema history: 2 — a sighting's ``kind`` is what changed (``added`` | ``missing``) and ``source`` how the
detector found it; an incident lists its ``sources``. A schema-1 file (one region ``kind``: ``segment`` |
``cluster`` | ``missing``, an incident's ``region_kinds``) is migrated in place, in one transaction, when
it is opened (``_migrate_1_to_2``): ``segment`` / ``cluster`` become kind ``added`` with that source,
``missing`` stays ``missing`` with source ``unknown`` — as ``fleet.report.RegionV1.upgrade`` reads v1 reports.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

SCHEMA_VERSION = 2
STATES = ("open", "acknowledged", "dismissed")
KINDS = ("added", "missing")  # fleet.report.KINDS: what changed
# action → the state it leads to
ACTIONS = {"ack": "acknowledged", "dismiss": "dismissed", "reopen": "open"}

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS incidents (
    id INTEGER PRIMARY KEY,
    kind TEXT NOT NULL,                 -- added | missing
    sources TEXT NOT NULL,              -- JSON list of how the detector found its sightings (segment, cluster, ...)
    label TEXT,
    state TEXT NOT NULL DEFAULT 'open',
    x REAL, y REAL, z REAL,             -- best world estimate (map frame, metres)
    gx REAL, gy REAL, n_ground INTEGER NOT NULL DEFAULT 0,   -- running mean of ground-plane estimates
    method TEXT NOT NULL,               -- ground | triangulated | unlocated
    first_stamp REAL NOT NULL, last_stamp REAL NOT NULL,
    n_sightings INTEGER NOT NULL DEFAULT 0,
    best_sighting_id INTEGER, best_score REAL, best_area REAL,
    robots TEXT NOT NULL DEFAULT '[]', cameras TEXT NOT NULL DEFAULT '[]',
    first_seen REAL, last_seen REAL,    -- monitor clock (epoch s) of the first / last sighting received
    created_at REAL NOT NULL, updated_at REAL NOT NULL, state_changed_at REAL
);
CREATE INDEX IF NOT EXISTS incidents_kind_g ON incidents(kind, gx, gy);
CREATE INDEX IF NOT EXISTS incidents_kind_xy ON incidents(kind, x, y);
CREATE INDEX IF NOT EXISTS incidents_last ON incidents(last_seen);
CREATE TABLE IF NOT EXISTS frames (
    id INTEGER PRIMARY KEY,
    robot_id TEXT NOT NULL, camera TEXT NOT NULL, stamp REAL NOT NULL, seq INTEGER NOT NULL,
    width INTEGER, height INTEGER,
    regions TEXT NOT NULL,              -- JSON list of all regions of the report (for overlays)
    query_jpeg BLOB, reference_jpeg BLOB
);
CREATE TABLE IF NOT EXISTS sightings (
    id INTEGER PRIMARY KEY,
    incident_id INTEGER NOT NULL REFERENCES incidents(id),
    frame_id INTEGER,                   -- NULL once the full frames were pruned
    robot_id TEXT NOT NULL, camera TEXT NOT NULL, detector_id TEXT, seq INTEGER, stamp REAL NOT NULL,
    kind TEXT NOT NULL, source TEXT NOT NULL DEFAULT 'unknown', label TEXT, score REAL NOT NULL,
    bbox TEXT NOT NULL, polygon TEXT NOT NULL, area REAL NOT NULL,
    image_w INTEGER, image_h INTEGER,
    ox REAL, oy REAL, oz REAL, dx REAL, dy REAL, dz REAL,   -- ray through the bbox centre (map)
    gx REAL, gy REAL, ground_clamped INTEGER,               -- ground-plane estimate
    reference_id TEXT, latency_ms REAL, received_at REAL NOT NULL
);
-- before/after thumbnails apart from the sightings, so pruning them frees whole pages
CREATE TABLE IF NOT EXISTS crops (
    sighting_id INTEGER PRIMARY KEY REFERENCES sightings(id),
    query_crop BLOB, reference_crop BLOB
);
CREATE INDEX IF NOT EXISTS sightings_incident ON sightings(incident_id, id);
CREATE INDEX IF NOT EXISTS sightings_robot ON sightings(robot_id, incident_id);
CREATE INDEX IF NOT EXISTS sightings_camera ON sightings(camera, incident_id);
CREATE INDEX IF NOT EXISTS sightings_recent ON sightings(robot_id, camera, stamp);
CREATE INDEX IF NOT EXISTS sightings_frame ON sightings(frame_id);
CREATE TABLE IF NOT EXISTS actions (
    id INTEGER PRIMARY KEY,
    incident_id INTEGER NOT NULL REFERENCES incidents(id),
    action TEXT NOT NULL, from_state TEXT NOT NULL, to_state TEXT NOT NULL,
    at REAL NOT NULL, operator TEXT NOT NULL DEFAULT '', note TEXT NOT NULL DEFAULT ''
);
CREATE INDEX IF NOT EXISTS actions_incident ON actions(incident_id, id);
CREATE TABLE IF NOT EXISTS robot_counts (
    robot_id TEXT PRIMARY KEY,
    reports INTEGER NOT NULL DEFAULT 0, cannot_compare INTEGER NOT NULL DEFAULT 0,
    malformed INTEGER NOT NULL DEFAULT 0, last_reason TEXT NOT NULL DEFAULT ''
);
"""


class DatabaseError(RuntimeError):
    """The monitor database cannot be used; the message names the file and what to do."""


class NotFound(LookupError):
    """An incident or sighting id that does not exist."""


class Conflict(ValueError):
    """An operator action that does not apply to the incident's current state."""


def _is_fleetwatch_db(path: Path, timeout: float) -> None:
    """Check an existing file read-only, so a file we cannot use is never written to."""
    try:
        ro = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=timeout)
    except sqlite3.Error as e:
        raise DatabaseError(f"{path}: cannot open the monitor database ({e}); check the path and permissions") from e
    try:
        rows = ro.execute("PRAGMA quick_check").fetchall()
        if rows != [("ok",)]:
            raise DatabaseError(
                f"{path}: the monitor database is corrupt (integrity check: {rows[0][0]!r}); it was left "
                "untouched — move it aside (keep it for recovery) or point [monitor] database / --db at "
                "another file"
            )
        tables = {r[0] for r in ro.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        if tables and "incidents" not in tables:
            raise DatabaseError(
                f"{path}: this SQLite file is not a fleetwatch monitor database (tables: {sorted(tables)}); "
                "it was left untouched — use --db to choose another file"
            )
        if "meta" in tables:
            row = ro.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
            if row and int(row[0]) > SCHEMA_VERSION:
                raise DatabaseError(
                    f"{path}: written by a newer fleetwatch (schema {row[0]} > {SCHEMA_VERSION}); upgrade "
                    "fleetwatch or use another file"
                )
    except sqlite3.OperationalError as e:
        if "locked" in str(e) or "busy" in str(e):
            raise _locked(path, e) from e
        raise DatabaseError(
            f"{path}: cannot read the monitor database ({e}); it was left untouched — move it aside or "
            "use --db to choose another file"
        ) from e
    except sqlite3.DatabaseError as e:
        raise DatabaseError(
            f"{path}: not a readable SQLite database ({e}); it was left untouched — move it aside (keep it "
            "for recovery) or use --db to choose another file"
        ) from e
    finally:
        ro.close()


def _locked(path: Path, e: Exception) -> DatabaseError:
    return DatabaseError(
        f"{path}: the monitor database is locked by another process ({e}); stop the other monitor (or the "
        "program holding the file) or use --db to choose another file"
    )


def _json(v: Any) -> str:
    return json.dumps(v, separators=(",", ":"))


def _schema_version(conn: sqlite3.Connection) -> int | None:
    """The file's schema, or None for a new, empty file."""
    tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    if "incidents" not in tables:
        return None
    row = conn.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone() if "meta" in tables else None
    return int(row[0]) if row else 1


# schema-1 region kind → (kind, source), as ``fleet.report.RegionV1.upgrade``
_V1_KIND = {"segment": ("added", "segment"), "cluster": ("added", "cluster"), "missing": ("missing", "unknown")}


def _migrate_1_to_2(conn: sqlite3.Connection, path: Path) -> None:
    """Split schema 1's one region ``kind`` into kind (what changed) and source (how it was found)."""
    conn.execute("BEGIN IMMEDIATE")
    try:
        conn.execute("ALTER TABLE sightings ADD COLUMN source TEXT NOT NULL DEFAULT 'unknown'")
        conn.execute("UPDATE sightings SET source=kind, kind='added' WHERE kind IN ('segment', 'cluster')")
        conn.execute("ALTER TABLE incidents RENAME COLUMN region_kinds TO sources")
        for iid, kinds in conn.execute("SELECT id, sources FROM incidents").fetchall():
            sources = sorted({_V1_KIND.get(k, ("", k))[1] for k in json.loads(kinds)})
            conn.execute("UPDATE incidents SET sources=? WHERE id=?", (_json(sources), iid))
        for fid, regions in conn.execute("SELECT id, regions FROM frames").fetchall():
            out = []
            for r in json.loads(regions):
                kind, source = _V1_KIND.get(r.get("kind"), (r.get("kind"), "unknown"))
                out.append({**r, "kind": kind, "source": source})
            conn.execute("UPDATE frames SET regions=? WHERE id=?", (_json(out), fid))
        conn.execute("UPDATE meta SET value='2' WHERE key='schema_version'")
        conn.execute("COMMIT")
    except BaseException:
        conn.execute("ROLLBACK")
        raise
    log.info("%s: migrated the monitor database from schema 1 to 2 (region kind / source)", path)


class Database:
    """Thread-safe access to the monitor's tables. Open with ``Database.open(path)``; close when done."""

    def __init__(self, conn: sqlite3.Connection, path: str):
        self._conn = conn
        self.path = path
        self.lock = threading.RLock()

    # ---------------------------------------------------------------- open / close
    @classmethod
    def open(cls, path: str | Path, timeout: float = 2.0) -> Database:
        """Open or create the database; a locked, corrupt or foreign file raises ``DatabaseError``."""
        p = Path(path)
        if str(p) != ":memory:":
            if p.is_dir():
                raise DatabaseError(f"{p}: is a directory; [monitor] database / --db must name a file")
            if p.exists() and p.stat().st_size > 0:
                _is_fleetwatch_db(p, timeout)
            elif not p.parent.exists():
                try:
                    p.parent.mkdir(parents=True, exist_ok=True)
                except OSError as e:
                    raise DatabaseError(f"{p}: cannot create the directory {p.parent} ({e.strerror})") from e
        try:
            conn = sqlite3.connect(str(p), timeout=timeout, check_same_thread=False, isolation_level=None)
        except sqlite3.Error as e:
            raise DatabaseError(f"{p}: cannot open the monitor database ({e})") from e
        try:
            mode = conn.execute("PRAGMA journal_mode=WAL").fetchone()[0]
            if str(p) != ":memory:" and mode.lower() != "wal":
                log.warning("%s: journal mode is %s, not WAL (file system without shared memory?)", p, mode)
            conn.execute("PRAGMA synchronous=NORMAL")
            conn.execute("PRAGMA foreign_keys=ON")
            version = _schema_version(conn)
            if version == 1:
                _migrate_1_to_2(conn, p)
            conn.executescript(_SCHEMA)
            conn.execute("INSERT OR IGNORE INTO meta(key, value) VALUES ('schema_version', ?)", (str(SCHEMA_VERSION),))
        except sqlite3.OperationalError as e:
            conn.close()
            if "locked" in str(e) or "busy" in str(e):
                raise _locked(p, e) from e
            raise DatabaseError(f"{p}: cannot prepare the monitor database ({e})") from e
        except sqlite3.DatabaseError as e:
            conn.close()
            raise DatabaseError(f"{p}: not a usable SQLite database ({e}); it was left untouched") from e
        return cls(conn, str(p))

    def close(self) -> None:
        with self.lock:
            self._conn.close()

    def __enter__(self) -> Database:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def execute(self, sql: str, params: Sequence[Any] = ()) -> sqlite3.Cursor:
        """Run one write statement (use ``query`` to read: rows are fetched under the lock)."""
        with self.lock:
            return self._conn.execute(sql, params)

    def query(self, sql: str, params: Sequence[Any] = ()) -> list[tuple]:
        with self.lock:
            return self._conn.execute(sql, params).fetchall()

    def transaction(self) -> _Txn:
        """``with db.transaction():`` — one atomic write (BEGIN IMMEDIATE … COMMIT / ROLLBACK)."""
        return _Txn(self)

    # ---------------------------------------------------------------- writes used by the ingest
    def insert_frame(self, robot_id: str, camera: str, stamp: float, seq: int, size: tuple[int, int],
                     regions: list[dict], query_jpeg: bytes, reference_jpeg: bytes) -> int:
        cur = self.execute(
            "INSERT INTO frames(robot_id, camera, stamp, seq, width, height, regions, query_jpeg, reference_jpeg)"
            " VALUES (?,?,?,?,?,?,?,?,?)",
            (robot_id, camera, stamp, seq, size[0], size[1], _json(regions), query_jpeg or None,
             reference_jpeg or None),
        )
        return int(cur.lastrowid)

    def insert_incident(self, row: dict[str, Any]) -> int:
        now = time.time()
        cur = self.execute(
            "INSERT INTO incidents(kind, sources, label, state, x, y, z, gx, gy, n_ground, method,"
            " first_stamp, last_stamp, n_sightings, robots, cameras, first_seen, last_seen, created_at, updated_at)"
            " VALUES (?,?,?,'open',?,?,?,?,?,?,?,?,?,0,'[]','[]',?,?,?,?)",
            (row["kind"], _json([]), row.get("label"), row.get("x"), row.get("y"), row.get("z"),
             row.get("gx"), row.get("gy"), 0, row["method"], row["stamp"], row["stamp"], row["seen"], row["seen"],
             now, now),
        )
        return int(cur.lastrowid)

    def insert_sighting(self, s: dict[str, Any]) -> int:
        cols = ("incident_id", "frame_id", "robot_id", "camera", "detector_id", "seq", "stamp", "kind", "source",
                "label", "score", "bbox", "polygon", "area", "image_w", "image_h", "ox", "oy", "oz", "dx", "dy", "dz",
                "gx", "gy", "ground_clamped", "reference_id", "latency_ms", "received_at")
        vals = [s.get(c) for c in cols]
        vals[cols.index("bbox")] = _json(list(s["bbox"]))
        vals[cols.index("polygon")] = _json([list(p) for p in s.get("polygon") or []])
        cur = self.execute(f"INSERT INTO sightings({','.join(cols)}) VALUES ({','.join('?' * len(cols))})", vals)
        sid = int(cur.lastrowid)
        if s.get("query_crop") or s.get("reference_crop"):
            self.execute("INSERT INTO crops(sighting_id, query_crop, reference_crop) VALUES (?,?,?)",
                         (sid, s.get("query_crop"), s.get("reference_crop")))
        return sid

    def update_incident(self, incident_id: int, fields: dict[str, Any]) -> None:
        fields = dict(fields, updated_at=time.time())
        for k in ("robots", "cameras", "sources"):
            if k in fields and not isinstance(fields[k], str):
                fields[k] = _json(sorted(fields[k]))
        sets = ", ".join(f"{k}=?" for k in fields)
        self.execute(f"UPDATE incidents SET {sets} WHERE id=?", [*fields.values(), incident_id])

    def bump_counts(self, robot_id: str, reports: int = 0, cannot_compare: int = 0, malformed: int = 0,
                    reason: str | None = None) -> None:
        self.execute(
            "INSERT INTO robot_counts(robot_id, reports, cannot_compare, malformed, last_reason) VALUES (?,?,?,?,?)"
            " ON CONFLICT(robot_id) DO UPDATE SET reports=reports+excluded.reports,"
            " cannot_compare=cannot_compare+excluded.cannot_compare, malformed=malformed+excluded.malformed,"
            " last_reason=CASE WHEN excluded.last_reason != '' THEN excluded.last_reason ELSE last_reason END",
            (robot_id, reports, cannot_compare, malformed, reason or ""),
        )

    def prune_images(self, incident_id: int, sighting_ids: Iterable[int]) -> None:
        """Drop the crops and full frames of these sightings (a frame goes once no sighting uses it)."""
        ids = sorted({int(k) for k in sighting_ids if k is not None})
        if not ids:
            return
        marks = ",".join("?" * len(ids))
        frames = [r[0] for r in self.query(
            f"SELECT DISTINCT frame_id FROM sightings WHERE incident_id=? AND id IN ({marks}) AND frame_id IS NOT NULL",
            (incident_id, *ids))]
        self.execute(f"UPDATE sightings SET frame_id=NULL WHERE incident_id=? AND id IN ({marks})",
                     (incident_id, *ids))
        self.execute(f"DELETE FROM crops WHERE sighting_id IN ({marks})", ids)
        for f in frames:
            self.execute("DELETE FROM frames WHERE id=? AND NOT EXISTS (SELECT 1 FROM sightings WHERE frame_id=?)",
                         (f, f))

    def delete_sightings(self, incident_id: int, sighting_ids: Iterable[int]) -> None:
        """Forget old sightings of an incident (their images first); its ``n_sightings`` still counts them."""
        ids = sorted({int(k) for k in sighting_ids if k is not None})
        if not ids:
            return
        self.prune_images(incident_id, ids)
        marks = ",".join("?" * len(ids))
        self.execute(f"DELETE FROM sightings WHERE incident_id=? AND id IN ({marks})", (incident_id, *ids))

    # ---------------------------------------------------------------- operator actions
    def apply_action(self, incident_id: int, action: str, operator: str = "", note: str = "") -> dict[str, Any]:
        """Move an incident to the action's state and record who did it when; returns the incident."""
        if action not in ACTIONS:
            raise ValueError(f"unknown action {action!r} (valid: {', '.join(ACTIONS)})")
        to_state = ACTIONS[action]
        with self.transaction():
            rows = self.query("SELECT state FROM incidents WHERE id=?", (incident_id,))
            row = rows[0] if rows else None
            if row is None:
                raise NotFound(f"no incident {incident_id}")
            if row[0] == to_state:
                raise Conflict(f"incident {incident_id} is already {to_state}")
            now = time.time()
            self.execute("UPDATE incidents SET state=?, state_changed_at=?, updated_at=? WHERE id=?",
                         (to_state, now, now, incident_id))
            self.execute("INSERT INTO actions(incident_id, action, from_state, to_state, at, operator, note)"
                         " VALUES (?,?,?,?,?,?,?)", (incident_id, action, row[0], to_state, now, operator, note))
        return self.incident(incident_id)

    # ---------------------------------------------------------------- reads
    def incident(self, incident_id: int) -> dict[str, Any]:
        rows = self._incident_rows("WHERE i.id=?", [incident_id], 1)
        if not rows:
            raise NotFound(f"no incident {incident_id}")
        return rows[0]

    def incidents(self, state: str | None = None, robot: str | None = None, kind: str | None = None,
                  camera: str | None = None, since: float | None = None, until: float | None = None,
                  limit: int = 200) -> list[dict[str, Any]]:
        """Incidents newest first (by last sighting received); filters combine with AND.

        ``since``/``until`` are monitor-clock times (epoch s): incidents seen at or after ``since`` and
        first seen at or before ``until``.
        """
        where, params = [], []
        if state:
            where.append("i.state=?")
            params.append(state)
        if kind:
            where.append("i.kind=?")
            params.append(kind)
        # on the incident's own robot / camera lists: old sightings may be gone, what saw it is not
        if robot and camera:
            where.append("EXISTS (SELECT 1 FROM json_each(i.cameras) WHERE value=?)")
            params.append(f"{robot}/{camera}")
        elif robot:
            where.append("EXISTS (SELECT 1 FROM json_each(i.robots) WHERE value=?)")
            params.append(robot)
        elif camera:
            where.append("EXISTS (SELECT 1 FROM json_each(i.cameras) WHERE substr(value, instr(value, '/') + 1)=?)")
            params.append(camera)
        if since is not None:
            where.append("i.last_seen>=?")
            params.append(since)
        if until is not None:
            where.append("i.first_seen<=?")
            params.append(until)
        clause = ("WHERE " + " AND ".join(where)) if where else ""
        return self._incident_rows(clause, params, limit)

    def _incident_rows(self, clause: str, params: list[Any], limit: int) -> list[dict[str, Any]]:
        sql = (
            "SELECT i.*, s.robot_id, s.camera, s.stamp, s.score, s.bbox, s.kind, s.label,"
            " c.sighting_id IS NOT NULL, s.frame_id, s.source"
            " FROM incidents i LEFT JOIN sightings s ON s.id = i.best_sighting_id"
            f" LEFT JOIN crops c ON c.sighting_id = s.id {clause}"
            " ORDER BY i.last_seen DESC, i.id DESC LIMIT ?"
        )
        with self.lock:
            cur = self._conn.execute(sql, [*params, int(limit)])
            names = [d[0] for d in cur.description]
            rows = cur.fetchall()
        n = len(names) - 10
        out = []
        for r in rows:
            d = dict(zip(names[:n], r[:n], strict=True))
            best = None
            if d["best_sighting_id"] is not None and r[n] is not None:
                sid = d["best_sighting_id"]
                best = {"sighting_id": sid, "robot_id": r[n], "camera": r[n + 1], "stamp": r[n + 2],
                        "score": r[n + 3], "bbox": json.loads(r[n + 4]), "kind": r[n + 5], "source": r[n + 9],
                        "label": r[n + 6],
                        "query_url": f"/api/sightings/{sid}/query.jpg" if r[n + 7] else None,
                        "reference_url": f"/api/sightings/{sid}/reference.jpg" if r[n + 7] else None,
                        "frame_url": f"/api/sightings/{sid}/frame.jpg" if r[n + 8] else None}
            out.append(_incident_dict(d, best))
        return out

    def sightings(self, incident_id: int, limit: int = 200) -> list[dict[str, Any]]:
        with self.lock:
            cur = self._conn.execute(
                "SELECT s.id, s.robot_id, s.camera, s.detector_id, s.seq, s.stamp, s.kind, s.label, s.score,"
                " s.bbox, s.polygon, s.image_w, s.image_h, s.gx, s.gy, s.ground_clamped, s.reference_id,"
                " s.latency_ms, c.query_crop IS NOT NULL, c.reference_crop IS NOT NULL, s.frame_id,"
                " f.query_jpeg IS NOT NULL, f.reference_jpeg IS NOT NULL, f.regions, s.source"
                " FROM sightings s LEFT JOIN frames f ON f.id = s.frame_id LEFT JOIN crops c ON c.sighting_id = s.id"
                " WHERE s.incident_id=? ORDER BY s.id DESC LIMIT ?", (incident_id, int(limit)))
            rows = cur.fetchall()
        out = []
        for r in rows:
            sid = r[0]
            out.append({
                "id": sid, "robot_id": r[1], "camera": r[2], "detector_id": r[3], "seq": r[4], "stamp": r[5],
                "kind": r[6], "source": r[24], "label": r[7], "score": r[8], "bbox": json.loads(r[9]),
                "polygon": json.loads(r[10]),
                "image_size": [r[11], r[12]],
                "ground": None if r[13] is None else {"x": r[13], "y": r[14], "clamped": bool(r[15])},
                "reference_id": r[16], "latency_ms": r[17],
                "query_url": f"/api/sightings/{sid}/query.jpg" if r[18] else None,
                "reference_url": f"/api/sightings/{sid}/reference.jpg" if r[19] else None,
                "frame_url": f"/api/sightings/{sid}/frame.jpg" if r[21] else None,
                "reference_frame_url": f"/api/sightings/{sid}/reference_frame.jpg" if r[22] else None,
                "frame_regions": json.loads(r[23]) if r[23] else [],
            })
        return out

    def actions(self, incident_id: int) -> list[dict[str, Any]]:
        rows = self.query("SELECT action, from_state, to_state, at, operator, note FROM actions"
                          " WHERE incident_id=? ORDER BY id", (incident_id,))
        return [dict(zip(("action", "from_state", "to_state", "at", "operator", "note"), r, strict=True)) for r in rows]

    def image(self, sighting_id: int, name: str) -> bytes:
        """A sighting's JPEG: ``query``/``reference`` crops or ``frame``/``reference_frame`` full frames."""
        sql = {
            "query": "SELECT query_crop FROM crops WHERE sighting_id=?",
            "reference": "SELECT reference_crop FROM crops WHERE sighting_id=?",
            "frame": "SELECT f.query_jpeg FROM sightings s JOIN frames f ON f.id=s.frame_id WHERE s.id=?",
            "reference_frame": "SELECT f.reference_jpeg FROM sightings s JOIN frames f ON f.id=s.frame_id"
                               " WHERE s.id=?",
        }.get(name)
        if sql is None:
            raise NotFound(f"no image {name!r} (valid: query, reference, frame, reference_frame)")
        rows = self.query(sql, (sighting_id,))
        row = rows[0] if rows else None
        if row is None or row[0] is None:
            raise NotFound(f"sighting {sighting_id} has no {name} image (unknown id, or pruned)")
        return bytes(row[0])

    def robot_counts(self) -> dict[str, dict[str, Any]]:
        rows = self.query("SELECT robot_id, reports, cannot_compare, malformed, last_reason FROM robot_counts")
        return {r[0]: {"reports": r[1], "cannot_compare": r[2], "malformed": r[3], "last_reason": r[4]}
                for r in rows}

    def count_incidents(self) -> dict[str, int]:
        rows = self.query("SELECT state, COUNT(*) FROM incidents GROUP BY state")
        out = dict.fromkeys(STATES, 0)
        out.update({r[0]: r[1] for r in rows})
        return out


class _Txn:
    def __init__(self, db: Database):
        self.db = db

    def __enter__(self) -> Database:
        self.db.lock.acquire()
        try:
            self.db._conn.execute("BEGIN IMMEDIATE")
        except BaseException:
            self.db.lock.release()
            raise
        return self.db

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self.db._conn.execute("ROLLBACK" if exc_type else "COMMIT")
        finally:
            self.db.lock.release()


def _incident_dict(d: dict[str, Any], best: dict[str, Any] | None) -> dict[str, Any]:
    pos = None if d["x"] is None else {"x": d["x"], "y": d["y"], "z": d["z"]}
    return {
        "id": d["id"], "kind": d["kind"], "sources": json.loads(d["sources"]), "label": d["label"],
        "state": d["state"], "position": pos, "method": d["method"],
        "first_stamp": d["first_stamp"], "last_stamp": d["last_stamp"], "n_sightings": d["n_sightings"],
        "first_seen": d["first_seen"], "last_seen": d["last_seen"],
        "robots": json.loads(d["robots"]), "cameras": json.loads(d["cameras"]),
        "best": best, "created_at": d["created_at"], "updated_at": d["updated_at"],
        "state_changed_at": d["state_changed_at"],
    }
