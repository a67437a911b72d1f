"""SQLite persistence of window reports (WAL mode, versioned schema). SQLite only."""

from __future__ import annotations

import json
import sqlite3
import threading
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from .schema import Diagnosis

SCHEMA = 1
_DDL = """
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


class ReportStore:
    """Window reports of every fleet in one SQLite file."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")
        with self._lock:
            self._db.executescript(_DDL)
            row = self._db.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
            if row is None:
                self._db.execute("INSERT INTO meta VALUES ('schema', ?)", (str(SCHEMA),))
            elif int(row[0]) != SCHEMA:
                raise RuntimeError(f"{self.path}: schema {row[0]}, this build knows {SCHEMA}")

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def add(self, d: Diagnosis) -> None:
        body = d.model_dump_json(by_alias=True)
        with self._lock:
            self._db.execute(
                "INSERT INTO reports (fleet, window_index, window_end, step_end, alarm, "
                "created_at, body) VALUES (?, ?, ?, ?, ?, ?, ?)",
                (
                    d.fleet,
                    d.window_index,
                    d.window_end,
                    d.step_end,
                    int(d.alarm),
                    datetime.now(UTC).isoformat(),
                    body,
                ),
            )

    def reports(self, fleet: str, *, limit: int = 100, since: float | None = None) -> list[Any]:
        """Reports of ``fleet`` with window_end > since, newest first, at most ``limit``."""
        q = "SELECT body FROM reports WHERE fleet = ?"
        args: list[Any] = [fleet]
        if since is not None:
            q += " AND window_end > ?"
            args.append(since)
        q += " ORDER BY id DESC LIMIT ?"
        args.append(limit)
        with self._lock:
            rows = self._db.execute(q, args).fetchall()
        return [json.loads(r[0]) for r in rows]

    def fleets(self) -> list[str]:
        with self._lock:
            return [r[0] for r in self._db.execute("SELECT DISTINCT fleet FROM reports")]

    def count(self, fleet: str) -> int:
        with self._lock:
            row = self._db.execute("SELECT COUNT(*) FROM reports WHERE fleet = ?", (fleet,))
            return int(row.fetchone()[0])
