"""SQLite persistence (WAL mode, versioned schema). SQLite only; no numerics.

Tables (schema 2):

- ``reports`` -- every window's Diagnosis (JSON body) with its fleet, window index and end.
- ``alarms`` -- transitions of a filter's status (healthy -> faulty, faulty -> healthy, ...).
- ``calibrations`` -- each calibration's CalibrationInfo (JSON) and the monitor's calibrated
  state (an opaque blob the monitor writes and reads back; see FleetMonitor.export_state).
- ``config`` -- the method options in force per fleet (set by ``PUT .../config``).

Durability: every write is its own transaction (autocommit) and returns after the WAL has it,
so a process killed with ``kill -9`` loses nothing it had written; ``synchronous=NORMAL``
can lose the last transactions only on an operating-system crash or power loss (set
``durable=True`` for ``synchronous=FULL``). A file of schema 1 is migrated in place.
"""

from __future__ import annotations

import fcntl
import json
import os
import sqlite3
import threading
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from .schema import CalibrationInfo, Diagnosis

SCHEMA = 2
_DDL_1 = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS reports (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    fleet TEXT NOT NULL,
    window_index INTEGER NOT NULL,
    window_end REAL NOT NULL,
    step_end INTEGER NOT NULL,
    alarm INTEGER NOT NULL,
    created_at TEXT NOT NULL,
    body TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS reports_fleet_end ON reports (fleet, window_end);
"""
_DDL_2 = """
CREATE INDEX IF NOT EXISTS reports_fleet_id ON reports (fleet, id);
CREATE TABLE IF NOT EXISTS alarms (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    fleet TEXT NOT NULL,
    filter_id INTEGER NOT NULL,
    window_index INTEGER,
    window_end REAL,
    previous TEXT NOT NULL,
    status TEXT NOT NULL,
    raised_by TEXT NOT NULL,
    summary TEXT NOT NULL,
    created_at TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS alarms_fleet ON alarms (fleet, id);
CREATE TABLE IF NOT EXISTS calibrations (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    fleet TEXT NOT NULL,
    created_at TEXT NOT NULL,
    config TEXT NOT NULL,
    info TEXT NOT NULL,
    state BLOB NOT NULL
);
CREATE TABLE IF NOT EXISTS config (
    fleet TEXT PRIMARY KEY,
    body TEXT NOT NULL,
    updated_at TEXT NOT NULL
);
"""


class StoreError(RuntimeError):
    """The database cannot be used: held by another service, or not a database."""


class DatabaseLock:
    """One service per database: an exclusive ``flock`` on ``<db>.lock``, which holds the
    holder's pid. The kernel drops it when the process ends, however it ends (``kill -9``
    too), so a stale lock file never blocks a restart.
    """

    def __init__(self, db: Path) -> None:
        self.path = db.with_name(db.name + ".lock")
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(self._fd, 64).decode(errors="replace").strip() or "unknown"
            os.close(self._fd)
            raise StoreError(
                f"--db {db} is in use by another fdi-service (pid {holder}; its lock "
                f"{self.path}): one service per database"
            ) from None
        os.ftruncate(self._fd, 0)
        os.write(self._fd, f"{os.getpid()}\n".encode())

    def release(self) -> None:
        if self._fd >= 0:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = -1


def _now() -> str:
    return datetime.now(UTC).isoformat()


class ReportStore:
    """Reports, alarm transitions, calibrations and configuration of every fleet, one file.

    Parameters
    ----------
    path : str or Path
        The SQLite file (its folder is created).
    durable : bool
        ``synchronous=FULL`` instead of ``NORMAL`` (survives power loss, slower writes).
    exclusive : bool
        Hold the file's :class:`DatabaseLock` while open (StoreError if another process
        holds it): two services writing one file would store every window twice.
    """

    def __init__(self, path: str | Path, *, durable: bool = False, exclusive: bool = True) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._exclusive = DatabaseLock(self.path) if exclusive else None
        except OSError as exc:
            raise StoreError(f"--db {self.path}: {exc.strerror or exc}") from None
        try:
            self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
            self._open(durable)
        except (sqlite3.Error, StoreError) as exc:
            if self._exclusive is not None:
                self._exclusive.release()
            if isinstance(exc, StoreError):
                raise
            raise StoreError(f"--db {self.path}: {exc}") from None

    def _open(self, durable: bool) -> None:
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute(f"PRAGMA synchronous={'FULL' if durable else 'NORMAL'}")
        with self._lock:
            self._db.executescript(_DDL_1)
            row = self._db.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
            version = SCHEMA if row is None else int(row[0])
            if version > SCHEMA:
                raise StoreError(f"{self.path}: schema {version}, this build knows {SCHEMA}")
            self._db.executescript(_DDL_2)  # schema 1 -> 2 only adds tables and an index
            self._db.execute("INSERT OR REPLACE INTO meta VALUES ('schema', ?)", (str(SCHEMA),))

    @property
    def schema_version(self) -> int:
        with self._lock:
            row = self._db.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
        return int(row[0])

    def close(self) -> None:
        with self._lock:
            self._db.close()
        if self._exclusive is not None:
            self._exclusive.release()

    # ---------------------------------------------------------------- reports
    def add(self, d: Diagnosis) -> None:
        body = d.model_dump_json(by_alias=True)
        with self._lock:
            self._db.execute(
                "INSERT INTO reports (fleet, window_index, window_end, step_end, alarm, "
                "created_at, body) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (d.fleet, d.window_index, d.window_end, d.step_end, int(d.alarm), _now(), body),
            )

    def reports(
        self,
        fleet: str,
        *,
        limit: int = 100,
        since: float | None = None,
        until: float | None = None,
        before_index: int | None = None,
        alarm_only: bool = False,
    ) -> list[Any]:
        """Reports of ``fleet``, newest first, at most ``limit``.

        Parameters
        ----------
        since, until : float, optional
            Only windows with ``since < window_end <= until`` [s].
        before_index : int, optional
            Only windows with a smaller window_index (the next page of a listing).
        alarm_only : bool
            Only windows that raised an alarm.
        """
        q = "SELECT body FROM reports WHERE fleet = ?"
        args: list[Any] = [fleet]
        if since is not None:
            q += " AND window_end > ?"
            args.append(since)
        if until is not None:
            q += " AND window_end <= ?"
            args.append(until)
        if before_index is not None:
            q += " AND window_index < ?"
            args.append(before_index)
        if alarm_only:
            q += " AND alarm = 1"
        q += " ORDER BY id DESC LIMIT ?"
        args.append(limit)
        with self._lock:
            rows = self._db.execute(q, args).fetchall()
        return [json.loads(r[0]) for r in rows]

    def latest(self, fleet: str) -> Diagnosis | None:
        """The newest report of ``fleet``, or None."""
        with self._lock:
            row = self._db.execute(
                "SELECT body FROM reports WHERE fleet = ? ORDER BY id DESC LIMIT 1", (fleet,)
            ).fetchone()
        return None if row is None else Diagnosis.model_validate_json(row[0])

    def fleets(self) -> list[str]:
        with self._lock:
            return [r[0] for r in self._db.execute("SELECT DISTINCT fleet FROM reports")]

    def count(self, fleet: str) -> int:
        with self._lock:
            row = self._db.execute("SELECT COUNT(*) FROM reports WHERE fleet = ?", (fleet,))
            return int(row.fetchone()[0])

    # ---------------------------------------------------------------- alarm transitions
    def add_transition(
        self,
        fleet: str,
        filter_id: int,
        window_index: int | None,
        window_end: float | None,
        previous: str,
        status: str,
        raised_by: list[str],
        summary: str,
    ) -> None:
        with self._lock:
            self._db.execute(
                "INSERT INTO alarms (fleet, filter_id, window_index, window_end, previous, "
                "status, raised_by, summary, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    fleet,
                    filter_id,
                    window_index,
                    window_end,
                    previous,
                    status,
                    json.dumps(raised_by),
                    summary,
                    _now(),
                ),
            )

    def transitions(
        self, fleet: str, *, limit: int = 100, filter_id: int | None = None
    ) -> list[dict[str, Any]]:
        """Status transitions of ``fleet`` (optionally of one filter), newest first."""
        q = (
            "SELECT filter_id, window_index, window_end, previous, status, raised_by, summary, "
            "created_at FROM alarms WHERE fleet = ?"
        )
        args: list[Any] = [fleet]
        if filter_id is not None:
            q += " AND filter_id = ?"
            args.append(filter_id)
        q += " ORDER BY id DESC LIMIT ?"
        args.append(limit)
        with self._lock:
            rows = self._db.execute(q, args).fetchall()
        keys = (
            "filter_id",
            "window_index",
            "window_end",
            "previous",
            "status",
            "raised_by",
            "summary",
            "created_at",
        )
        out = [dict(zip(keys, r, strict=True)) for r in rows]
        for o in out:
            o["raised_by"] = json.loads(o["raised_by"])
        return out

    # ---------------------------------------------------------------- calibrations
    def add_calibration(
        self, fleet: str, config: dict[str, Any], info: CalibrationInfo, state: bytes
    ) -> None:
        with self._lock:
            self._db.execute(
                "INSERT INTO calibrations (fleet, created_at, config, info, state) "
                "VALUES (?, ?, ?, ?, ?)",
                (fleet, _now(), json.dumps(config), info.model_dump_json(), state),
            )

    def latest_calibration(self, fleet: str) -> tuple[dict[str, Any], bytes] | None:
        """The newest calibration of ``fleet``: (config it was made with, state blob)."""
        with self._lock:
            row = self._db.execute(
                "SELECT config, state FROM calibrations WHERE fleet = ? ORDER BY id DESC LIMIT 1",
                (fleet,),
            ).fetchone()
        return None if row is None else (json.loads(row[0]), bytes(row[1]))

    def calibration_count(self, fleet: str) -> int:
        with self._lock:
            row = self._db.execute("SELECT COUNT(*) FROM calibrations WHERE fleet = ?", (fleet,))
            return int(row.fetchone()[0])

    # ---------------------------------------------------------------- configuration
    def set_config(self, fleet: str, body: dict[str, Any]) -> None:
        with self._lock:
            self._db.execute(
                "INSERT OR REPLACE INTO config (fleet, body, updated_at) VALUES (?, ?, ?)",
                (fleet, json.dumps(body), _now()),
            )

    def config(self, fleet: str) -> dict[str, Any] | None:
        with self._lock:
            row = self._db.execute("SELECT body FROM config WHERE fleet = ?", (fleet,)).fetchone()
        return None if row is None else dict(json.loads(row[0]))
