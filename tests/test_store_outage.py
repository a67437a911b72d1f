"""The store when its file refuses writes (real SQLite files): full (``max_page_count``),
locked by another writer; nothing is lost up to the bound, the reads see what waits, and the
queue is written in order once the file takes writes again."""

from __future__ import annotations

import sqlite3
import time
from pathlib import Path

from fdi_service.schema import Diagnosis
from fdi_service.store import ReportStore


def _report(i: int, fleet: str = "f", size: int = 0) -> Diagnosis:
    return Diagnosis.model_validate(
        {
            "fleet": fleet,
            "window_index": i,
            "window_start": 10.0 * i,
            "window_end": 10.0 * i + 9,
            "step_end": 10 * i + 9,
            "n_samples": 100,
            "alarm": i % 2 == 1,
            "summary": f"window {i}" + " " * size,
            "global": None,
            "bank": [],
            "sensitivity": [],
            "minmax": [],
            "isolated": [],
            "raised_by": [],
            "status": {},
        }
    )


def _stored_windows(path: Path) -> list[int]:
    with sqlite3.connect(path) as con:
        return [r[0] for r in con.execute("SELECT window_index FROM reports ORDER BY id")]


def _wait(cond: object, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():  # type: ignore[operator]
            return
        time.sleep(0.05)
    raise AssertionError("condition not met in time")


def test_a_locked_file_queues_the_writes_and_takes_them_in_order_later(tmp_path: Path) -> None:
    db = tmp_path / "r.sqlite"
    store = ReportStore(db)
    try:
        store.add(_report(0))
        other = sqlite3.connect(db, isolation_level=None)
        other.execute("BEGIN EXCLUSIVE")  # another writer holds the file
        for i in range(1, 6):
            store.add(_report(i))
        store.add_transition("f", 2, 3, 39.0, "healthy", "faulty", ["bank:2"], "filter 2 faulty")
        st = store.status()
        assert st["queued"] == 6 and st["lost"] == 0 and "locked" in (st["error"] or "")
        assert st["unstored"] == {"f": [1, 2, 3, 4, 5]}
        # the reads see what waits, newest first, as if stored
        assert [r["window_index"] for r in store.reports("f")] == [5, 4, 3, 2, 1, 0]
        assert [r["window_index"] for r in store.reports("f", alarm_only=True)] == [5, 3, 1]
        assert store.latest("f").window_index == 5  # type: ignore[union-attr]
        assert store.count("f") == 6
        assert store.transitions("f")[0]["status"] == "faulty"
        other.execute("ROLLBACK")
        other.close()
        _wait(lambda: store.status()["queued"] == 0)
        assert store.status()["error"] is None
        assert _stored_windows(db) == [0, 1, 2, 3, 4, 5]
        assert [t["status"] for t in store.transitions("f")] == ["faulty"]
    finally:
        store.close()


def test_a_full_file_keeps_the_bound_and_counts_what_is_beyond(tmp_path: Path) -> None:
    db = tmp_path / "r.sqlite"
    store = ReportStore(db, max_mb=0.01, queue_writes=4)  # room for the schema only
    try:
        for i in range(7):
            store.add(_report(i, size=5000))  # each report needs pages of its own
        store.add_transition("f", 1, 6, 69.0, "healthy", "faulty", ["bank:1"], "filter 1")
        st = store.status()
        assert "full" in (st["error"] or ""), st
        # the bound holds the newest reports and the transition; the oldest reports went
        assert st["queued"] == 4 and st["lost"] == 4 and st["unstored"] == {"f": [4, 5, 6]}
        assert [r["window_index"] for r in store.reports("f")] == [6, 5, 4]
        assert store.transitions("f")[0]["filter_id"] == 1
        assert _stored_windows(db) == []
    finally:
        store.close()


def test_a_read_only_database_queues_the_writes_and_takes_them_later(tmp_path: Path) -> None:
    """SQLite's own read-only error (SQLITE_READONLY), as a file that turns read-only under a
    running service gives it. As root a mount cannot be made read-only under a writer (Linux
    answers 'busy') and file modes do not bind root, so the test sets the connection's
    ``query_only``: the same error code, through the same write path."""
    db = tmp_path / "r.sqlite"
    store = ReportStore(db)
    try:
        store.add(_report(0))
        with store._lock:
            store._db.execute("PRAGMA query_only = ON")
        for i in range(1, 4):
            store.add(_report(i))
        st = store.status()
        assert "readonly" in (st["error"] or ""), st
        assert st["queued"] == 3 and st["lost"] == 0 and st["unstored"] == {"f": [1, 2, 3]}
        assert [r["window_index"] for r in store.reports("f")] == [3, 2, 1, 0]
        with store._lock:
            store._db.execute("PRAGMA query_only = OFF")
        _wait(lambda: store.status()["queued"] == 0)
        assert store.status()["error"] is None
        assert _stored_windows(db) == [0, 1, 2, 3]
    finally:
        store.close()
