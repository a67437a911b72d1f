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

A write that fails (disk full, ``--db-max-mb`` reached, the file locked by another writer,
an I/O error) is not lost and does not stop the service: it waits in memory, in order,
bounded by count and bytes, and the writes that follow queue behind it; a thread retries
every RETRY_SECONDS and writes the queue in order once the file takes writes again. Beyond
the bound the oldest queued *reports* go first (transitions, calibrations and configuration
are kept), each counted as ``lost``. The reads merge what waits: a report or a transition
in memory is returned as if stored, and :meth:`ReportStore.status` says which windows are
only in memory.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import sqlite3
import threading
from collections import deque
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from .schema import CalibrationInfo, Diagnosis

log = logging.getLogger(__name__)
SCHEMA = 2
#: how often queued writes are retried while the file refuses them [s]
RETRY_SECONDS = 1.0
#: how long a write waits for another process's write lock before it is queued [s] (the
#: worker must not stall behind a locked file)
BUSY_TIMEOUT = 0.25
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


@dataclass
class _Write:
    """One write that waits: its statement and, for the reads, what it holds."""

    kind: str  # report | transition | calibration | config
    fleet: str
    sql: str
    params: tuple[Any, ...]
    nbytes: int
    row: dict[str, Any] | None = None  # a report's body or a transition's row, as read
    window: int | None = None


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
    max_mb : float, optional
        Bound of the file [MiB] (SQLite's ``max_page_count``): beyond it writes fail as on
        a full disk, and queue.
    queue_writes, queue_mb : int, float
        Bounds of the writes kept in memory while the file refuses them [writes, MiB].
    """

    def __init__(
        self,
        path: str | Path,
        *,
        durable: bool = False,
        exclusive: bool = True,
        max_mb: float | None = None,
        queue_writes: int = 10_000,
        queue_mb: float = 64.0,
    ) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._pending: deque[_Write] = deque()
        self._pending_bytes = 0
        self._queue_writes, self._queue_bytes = queue_writes, int(queue_mb * (1 << 20))
        #: the last write error while writes wait (None: the file takes writes)
        self.error: str | None = None
        self.errors = 0  # writes that failed, retries included
        self.lost = 0  # queued reports dropped beyond the bound
        self._retry = threading.Event()
        self._closed = threading.Event()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._exclusive = DatabaseLock(self.path) if exclusive else None
        except OSError as exc:
            raise StoreError(f"--db {self.path}: {exc.strerror or exc}") from None
        try:
            self._db = sqlite3.connect(
                self.path, check_same_thread=False, isolation_level=None, timeout=BUSY_TIMEOUT
            )
            self._open(durable)
            if max_mb is not None:
                page = int(self._db.execute("PRAGMA page_size").fetchone()[0])
                self._db.execute(
                    f"PRAGMA max_page_count = {max(1, int(max_mb * (1 << 20) / page))}"
                )
        except (sqlite3.Error, StoreError) as exc:
            if self._exclusive is not None:
                self._exclusive.release()
            if isinstance(exc, StoreError):
                raise
            raise StoreError(f"--db {self.path}: {exc}") from None
        self._retrier = threading.Thread(target=self._retry_loop, name="fdi-store", daemon=True)
        self._retrier.start()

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
        """Write what waits if the file takes it (the rest is lost, logged), then close."""
        self._closed.set()
        self._retry.set()
        self._retrier.join(timeout=5)
        with self._lock:
            self._flush()
            if self._pending:
                log.error(
                    "store: %d writes still in memory at exit, not stored (%s)",
                    len(self._pending),
                    self.error,
                )
            self._db.close()
        if self._exclusive is not None:
            self._exclusive.release()

    # ---------------------------------------------------------------- writes
    def _write(self, w: _Write) -> None:
        """Execute ``w`` now, or queue it behind those that wait (module docstring)."""
        with self._lock:
            if not self._pending:
                try:
                    self._db.execute(w.sql, w.params)
                    return
                except sqlite3.Error as exc:
                    self._failed(exc)
            self._pending.append(w)
            self._pending_bytes += w.nbytes
            self._bound()
        self._retry.set()

    def _failed(self, exc: sqlite3.Error) -> None:
        self.errors += 1
        text = f"{type(exc).__name__}: {exc}"
        if text != self.error:
            log.error("store: a write to %s failed (%s): writes wait in memory", self.path, text)
        self.error = text

    def _bound(self) -> None:
        """Drop the oldest queued reports beyond the bounds (the other writes are kept)."""
        while self._pending and (
            len(self._pending) > self._queue_writes or self._pending_bytes > self._queue_bytes
        ):
            i = next((i for i, w in enumerate(self._pending) if w.kind == "report"), None)
            if i is None:
                return
            w = self._pending[i]
            del self._pending[i]
            self._pending_bytes -= w.nbytes
            self.lost += 1
            if self.lost % 100 == 1:
                log.error(
                    "store: %d queued reports dropped so far (bound %d writes, %d MiB)",
                    self.lost,
                    self._queue_writes,
                    self._queue_bytes >> 20,
                )

    def _flush(self) -> None:
        """Write what waits, in order, until the first failure (caller holds the lock)."""
        done = 0
        while self._pending:
            w = self._pending[0]
            try:
                self._db.execute(w.sql, w.params)
            except sqlite3.Error as exc:
                self._failed(exc)
                return
            self._pending.popleft()
            self._pending_bytes -= w.nbytes
            done += 1
        if done:
            log.warning("store: %s takes writes again: %d queued writes stored", self.path, done)
        self.error = None

    def _retry_loop(self) -> None:
        while not self._closed.is_set():
            self._retry.wait(RETRY_SECONDS)
            self._retry.clear()
            if self._closed.is_set():
                return
            with self._lock:
                if self._pending:
                    self._flush()
                failing = bool(self._pending)
            if failing:  # at most one attempt per RETRY_SECONDS while the file refuses
                self._closed.wait(RETRY_SECONDS)

    def status(self) -> dict[str, Any]:
        """The store's health: the last error while writes wait, how many wait (and their
        bytes), how many reports were lost, the failed writes, and per fleet the windows
        only in memory."""
        with self._lock:
            unstored: dict[str, list[int]] = {}
            for w in self._pending:
                if w.kind == "report" and w.window is not None:
                    unstored.setdefault(w.fleet, []).append(w.window)
            return {
                "error": self.error,
                "queued": len(self._pending),
                "queued_bytes": self._pending_bytes,
                "lost": self.lost,
                "errors": self.errors,
                "unstored": unstored,
            }

    def _waiting(self, kind: str, fleet: str) -> list[dict[str, Any]]:
        """The rows of ``kind`` of ``fleet`` that wait in memory, newest first (lock held)."""
        return [
            w.row
            for w in reversed(self._pending)
            if w.kind == kind and w.fleet == fleet and w.row is not None
        ]

    # ---------------------------------------------------------------- reports
    def add(self, d: Diagnosis) -> None:
        body = d.model_dump_json(by_alias=True)
        self._write(
            _Write(
                "report",
                d.fleet,
                "INSERT INTO reports (fleet, window_index, window_end, step_end, alarm, "
                "created_at, body) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (d.fleet, d.window_index, d.window_end, d.step_end, int(d.alarm), _now(), body),
                len(body),
                json.loads(body),
                d.window_index,
            )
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
            waiting = [
                r
                for r in self._waiting("report", fleet)
                if (since is None or r["window_end"] > since)
                and (until is None or r["window_end"] <= until)
                and (before_index is None or r["window_index"] < before_index)
                and (not alarm_only or r["alarm"])
            ]
        return (waiting + [json.loads(r[0]) for r in rows])[:limit]

    def latest(self, fleet: str) -> Diagnosis | None:
        """The newest report of ``fleet``, or None."""
        with self._lock:
            waiting = self._waiting("report", fleet)
            if waiting:
                return Diagnosis.model_validate(waiting[0])
            row = self._db.execute(
                "SELECT body FROM reports WHERE fleet = ? ORDER BY id DESC LIMIT 1", (fleet,)
            ).fetchone()
        return None if row is None else Diagnosis.model_validate_json(row[0])

    def fleets(self) -> list[str]:
        with self._lock:
            stored = [r[0] for r in self._db.execute("SELECT DISTINCT fleet FROM reports")]
            waiting = {w.fleet for w in self._pending if w.kind == "report"}
            return stored + sorted(waiting - set(stored))

    def count(self, fleet: str) -> int:
        with self._lock:
            row = self._db.execute("SELECT COUNT(*) FROM reports WHERE fleet = ?", (fleet,))
            return int(row.fetchone()[0]) + len(self._waiting("report", fleet))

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
        now = _now()
        row = {
            "filter_id": filter_id,
            "window_index": window_index,
            "window_end": window_end,
            "previous": previous,
            "status": status,
            "raised_by": raised_by,
            "summary": summary,
            "created_at": now,
        }
        self._write(
            _Write(
                "transition",
                fleet,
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
                    now,
                ),
                len(summary) + 200,
                row,
            )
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
            waiting = [
                dict(r)
                for r in self._waiting("transition", fleet)
                if filter_id is None or r["filter_id"] == filter_id
            ]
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
        return (waiting + out)[:limit]

    # ---------------------------------------------------------------- calibrations
    def add_calibration(
        self, fleet: str, config: dict[str, Any], info: CalibrationInfo, state: bytes
    ) -> None:
        info_json = info.model_dump_json()
        self._write(
            _Write(
                "calibration",
                fleet,
                "INSERT INTO calibrations (fleet, created_at, config, info, state) "
                "VALUES (?, ?, ?, ?, ?)",
                (fleet, _now(), json.dumps(config), info_json, state),
                len(state) + len(info_json),
            )
        )

    def latest_calibration(self, fleet: str) -> tuple[dict[str, Any], bytes] | None:
        """The newest calibration of ``fleet``: (config it was made with, state blob)."""
        with self._lock:
            waiting = self._newest_params("calibration", fleet)
            if waiting is not None:
                return json.loads(waiting[2]), bytes(waiting[4])
            row = self._db.execute(
                "SELECT config, state FROM calibrations WHERE fleet = ? ORDER BY id DESC LIMIT 1",
                (fleet,),
            ).fetchone()
        return None if row is None else (json.loads(row[0]), bytes(row[1]))

    def _newest_params(self, kind: str, fleet: str) -> tuple[Any, ...] | None:
        """The statement parameters of the newest waiting write of ``kind`` (lock held)."""
        return next(
            (w.params for w in reversed(self._pending) if w.kind == kind and w.fleet == fleet),
            None,
        )

    def calibration_count(self, fleet: str) -> int:
        with self._lock:
            row = self._db.execute("SELECT COUNT(*) FROM calibrations WHERE fleet = ?", (fleet,))
            return int(row.fetchone()[0])

    # ---------------------------------------------------------------- configuration
    def set_config(self, fleet: str, body: dict[str, Any]) -> None:
        text = json.dumps(body)
        self._write(
            _Write(
                "config",
                fleet,
                "INSERT OR REPLACE INTO config (fleet, body, updated_at) VALUES (?, ?, ?)",
                (fleet, text, _now()),
                len(text),
            )
        )

    def config(self, fleet: str) -> dict[str, Any] | None:
        with self._lock:
            waiting = self._newest_params("config", fleet)
            if waiting is not None:
                return dict(json.loads(waiting[1]))
            row = self._db.execute("SELECT body FROM config WHERE fleet = ?", (fleet,)).fetchone()
        return None if row is None else dict(json.loads(row[0]))
