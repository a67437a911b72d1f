"""The ingest path's plumbing: the bounded queue between transport and worker, the counters
of what came in and what was dropped, and handing freed heap back to the OS.

The queue is bounded twice, in messages and in payload bytes (a batch of 1,000 ships is
160 kB, so a count alone would let a backlog take gigabytes); ``put`` waits for room up to a
timeout (back-pressure through the transport to the publisher), then the caller drops the
message and counts it as ``overload``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import logging
import os
import threading
import time
from collections import defaultdict, deque
from typing import Any

__all__ = [
    "MMAP_THRESHOLD",
    "TRIM_SECONDS",
    "TRIM_THRESHOLD",
    "IngestCounters",
    "IngestQueue",
    "release_memory",
    "tune_malloc",
]

log = logging.getLogger(__name__)
#: how often the worker hands freed heap back to the OS (release_memory) [s]: without it
#: the resident set grows by the freed per-step temporaries (glibc's mmap threshold adapts
#: upwards, so large arrays come from the heap); a trim costs milliseconds, so once a second
#: is about 1 % of the worker's time (docs/benchmarks.md, "Fleet scale")
TRIM_SECONDS = 1.0
#: the smallest allocation glibc maps on its own instead of taking from the heap [bytes]:
#: the largest it accepts (HEAP_MAX / 2 on 64-bit), the ceiling its dynamic rule climbs to
MMAP_THRESHOLD = 32 * 1024 * 1024
#: the free top of a heap glibc keeps instead of handing back at once [bytes]: above a
#: step's temporaries, so that a heap is not shrunk and grown again within every step
#: (release_memory still hands everything free back every TRIM_SECONDS)
TRIM_THRESHOLD = 256 * 1024 * 1024
#: glibc's mallopt parameters
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


class IngestCounters:
    """Thread-safe counters of what came in and what was dropped, by reason."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.received = 0
        #: payload bytes of the estimate batches received (what the transport brought)
        self.estimate_bytes = 0
        self.processed = 0
        self.dropped: dict[str, int] = defaultdict(int)
        self._logged: set[str] = set()

    def receive(self, estimate_bytes: int = 0) -> None:
        """One message received; ``estimate_bytes``: its payload's, if an estimate batch."""
        with self._lock:
            self.received += 1
            self.estimate_bytes += estimate_bytes

    def process(self, n: int = 1) -> None:
        with self._lock:
            self.processed += n

    def drop(self, reason: str, detail: str) -> None:
        with self._lock:
            self.dropped[reason] += 1
            first = reason not in self._logged
            self._logged.add(reason)
        if first:
            log.warning("dropping message (%s): %s (logged once per reason)", reason, detail)

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            return {
                "received": self.received,
                "estimate_bytes": self.estimate_bytes,
                "processed": self.processed,
                "dropped": dict(self.dropped),
                "dropped_total": sum(self.dropped.values()),
            }


@functools.cache
def _libc() -> Any:
    """The C library, looked up once (``find_library`` runs ``ldconfig`` in a subprocess)."""
    name = ctypes.util.find_library("c")
    try:
        return None if name is None else ctypes.CDLL(name)
    except OSError:
        return None


def release_memory() -> None:
    """Hand freed heap back to the OS (glibc's ``malloc_trim``; nothing elsewhere).

    A calibration holds the whole reference period at once (hundreds of MB at 1,000 ships),
    and a drained ingest backlog up to ``queue_bytes``; glibc keeps most of such a heap
    mapped, so the resident set would stay at the peak (about twice the steady one).
    Called after each calibration and every TRIM_SECONDS.
    """
    libc = _libc()
    if libc is not None and hasattr(libc, "malloc_trim"):
        libc.malloc_trim(0)


class IngestQueue:
    """FIFO bounded in items and in payload bytes; ``put`` waits for room up to a timeout.

    One message larger than the byte bound is still taken when the queue is empty, so a
    legal payload is never refused for its size alone.
    """

    def __init__(self, max_items: int, max_bytes: int) -> None:
        self.max_items = max_items
        self.max_bytes = max_bytes
        self.bytes = 0
        self._items: deque[tuple[Any, int]] = deque()
        self._cond = threading.Condition()

    def __len__(self) -> int:
        return len(self._items)

    def put(self, item: Any, nbytes: int, timeout: float) -> bool:
        """Append ``item`` (of ``nbytes``); False if no room came within ``timeout`` [s]."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._items and (
                len(self._items) >= self.max_items or self.bytes + nbytes > self.max_bytes
            ):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            self._items.append((item, nbytes))
            self.bytes += nbytes
            self._cond.notify_all()
            return True

    def put_nowait(self, item: Any) -> None:
        """Append a control item (no size, never refused)."""
        with self._cond:
            self._items.append((item, 0))
            self._cond.notify_all()

    def get(self) -> Any:
        with self._cond:
            while not self._items:
                self._cond.wait()
            item, nbytes = self._items.popleft()
            self.bytes -= nbytes
            self._cond.notify_all()
            return item


def tune_malloc() -> bool:
    """Fix glibc's mmap and trim thresholds (MMAP_THRESHOLD, TRIM_THRESHOLD) for the process;
    whether they were taken (False off glibc, or with ``FDI_MALLOC_TUNING=off``).

    The worker is a thread, so its arrays come from one of glibc's thread arenas. With the
    default, dynamic thresholds, a shard's per-step temporaries went back to the OS and were
    faulted in again at every step: measured through the routers (``benchmarks.routed``),
    a shard of about 500 ships took some 1,100 minor page faults a step and a quarter of its
    CPU as system time; with both thresholds fixed, about 55 a step and 3-4 %. One of the two
    alone is not enough: setting either turns glibc's dynamic rule off for both, leaving the
    other at its 128 kB default. Call once, at the start of a service process
    (``fdi-service`` does).
    """
    libc = _libc()
    off = os.environ.get("FDI_MALLOC_TUNING", "on") == "off"
    if off or libc is None or not hasattr(libc, "mallopt"):
        return False
    mmap_ok = libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD) == 1
    trim_ok = libc.mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD) == 1
    return bool(mmap_ok and trim_ok)
