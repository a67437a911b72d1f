"""Zenoh side of the service: subscribe, decode, hand to the monitor; publish alarms.

Zenoh callbacks only copy the payload into a bounded queue; one worker thread decodes,
validates and feeds the monitor, so a slow test never runs on Zenoh's threads. The queue is
bounded twice, in messages (``queue_size``) and in payload bytes (``queue_bytes``: a batch of
1,000 ships is 160 kB, so a count alone would let a backlog take gigabytes). When either bound
is reached the callback waits (back-pressure through Zenoh to the publisher) up to
``put_timeout`` seconds, then drops the message and counts it as ``overload``.

Malformed messages are counted under ``dropped`` by reason, logged once per reason, and
dropped; they never stop the worker. Estimates that arrive before their filter's descriptor
(Zenoh orders messages per key, not across keys) wait in a bounded buffer per fleet and are
replayed, in step order, when the descriptor comes; the service asks for it by a query.

Out (README "Zenoh key space"):

- ``fdi/{fleet}/alarms/{filter}`` -- an AlarmEvent for every window that isolates the filter
  (``fdi/{fleet}/alarms/unisolated`` when no filter is isolated);
- ``fdi/{fleet}/health/{filter}`` -- the filter's FilterHealth (status and latest statistics)
  after every window and every status change, also answered by a queryable on
  ``fdi/{fleet}/health/**``;
- a liveliness token ``fdi/services/{instance}`` while the service runs.

Persistence: a window's report and its status changes are written to SQLite before the
monitor's lock is released, so the HTTP API never shows a report the file does not have.
A new calibration is saved with its options; when a fleet reappears after a restart, its
saved options, calibration, window count and statuses are restored.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import logging
import os
import socket
import threading
import time
import uuid
from collections import defaultdict, deque
from collections.abc import Callable
from typing import Any, TypeVar

from pydantic import ValidationError

from .events import EventHub
from .metrics import Histogram, RateWindow
from .monitor import FleetMonitor, Monitor, MonitorConfig, Rejected
from .schema import (
    AlarmEvent,
    DecodeError,
    Diagnosis,
    EstimateArrays,
    FilterDescriptor,
    StatusChange,
    alarms_key,
    decode_estimates,
    descriptor_key,
    health_key,
    liveliness_key,
)
from .store import ReportStore

log = logging.getLogger(__name__)

_STOP = object()
#: how often the worker hands freed heap back to the OS (release_memory) [s]. Measured at
#: 1,000 ships x 16 filters: without it the resident set grew by ~130 MB of freed per-step
#: temporaries (glibc's mmap threshold adapts upwards, so large arrays come from the heap);
#: one trim costs 5-12 ms, so once a second is ~1 % of the worker's time.
TRIM_SECONDS = 1.0
_T = TypeVar("_T")


class IngestCounters:
    """Thread-safe counters of what came in and what was dropped, by reason."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.received = 0
        self.processed = 0
        self.dropped: dict[str, int] = defaultdict(int)
        self._logged: set[str] = set()

    def receive(self) -> None:
        with self._lock:
            self.received += 1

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
    mapped, so the resident set would stay at the peak (seen: 367 MB steady at 200 ships,
    190 MB after the trim). Called after each calibration and every TRIM_SECONDS.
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


class ServiceBus:
    """Owns the Zenoh session of the service, the ingest queue and the worker thread.

    Parameters
    ----------
    conf : zenoh.Config
        Ready configuration (built at the CLI edge).
    fleet : str
        Fleet to monitor, or ``*`` for all.
    monitor, store : Monitor, ReportStore
    on_diagnosis : callable, optional
        Called (in the worker thread) with each new diagnosis after it is stored.
    """

    def __init__(
        self,
        conf: Any,
        fleet: str,
        monitor: Monitor,
        store: ReportStore,
        *,
        queue_size: int = 10_000,
        queue_bytes: int = 64 << 20,
        put_timeout: float = 5.0,
        orphan_limit: int = 1_000,
        on_diagnosis: Callable[[Diagnosis], None] | None = None,
        hub: EventHub | None = None,
    ) -> None:
        self.conf = conf
        self.fleet = fleet
        self.monitor = monitor
        self.store = store
        self.hub = hub or EventHub()
        self.instance = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.counters = IngestCounters()
        self.queue_size = queue_size
        self.step_seconds = Histogram()  # handling of a batch that closed no window
        self.window_seconds = Histogram()  # handling of a batch that closed a window
        self.sample_rate = RateWindow()  # (filter, ship) samples ingested per second
        self.alarms_total: dict[str, int] = defaultdict(int)
        self.windows_total: dict[str, int] = defaultdict(int)
        self._saved_cal: dict[str, object] = {}
        # health of every filter as published (the queryable answers from it, never waiting
        # for the worker's lock)
        self._health: dict[str, bytes] = {}
        self._health_lists: dict[tuple[str, str | None], bytes] = {}
        self._health_lock = threading.Lock()
        self.lock = threading.RLock()  # guards the monitor (worker writes, API reads)
        self.queue_bytes = queue_bytes
        self._q = IngestQueue(queue_size, queue_bytes)
        self._put_timeout = put_timeout
        self._on_diagnosis = on_diagnosis
        self._session: Any = None
        self._entities: list[Any] = []
        self._worker: threading.Thread | None = None
        self._asked: dict[tuple[str, int], float] = {}
        # estimates that overtook their filter's descriptor wait here (bounded) for it
        self._orphans: dict[str, deque[EstimateArrays]] = defaultdict(
            lambda: deque(maxlen=orphan_limit)
        )

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> None:
        import zenoh

        self._session = zenoh.open(self.conf)
        f = self.fleet
        self._entities = [
            self._session.declare_subscriber(
                f"fleet/{f}/filters/*/estimates", lambda s: self._enqueue("estimates", s)
            ),
            self._session.declare_subscriber(
                f"fleet/{f}/filters/*/descriptor", lambda s: self._enqueue("descriptor", s)
            ),
            self._session.declare_queryable(f"fdi/{f}/health/**", self._on_health_query),
            self._session.liveliness().declare_token(liveliness_key(self.instance)),
        ]
        self._worker = threading.Thread(target=self._run, name="fdi-ingest", daemon=True)
        self._worker.start()
        self._query_descriptors(f"fleet/{f}/filters/*/descriptor")

    def stop(self) -> None:
        if self._worker is not None:
            self._q.put_nowait(_STOP)
            self._worker.join(timeout=10)
            self._worker = None
        for e in self._entities:
            e.undeclare()
        self._entities = []
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> ServiceBus:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def queue_depth(self) -> int:
        return len(self._q)

    @property
    def queued_bytes(self) -> int:
        return self._q.bytes

    # ---------------------------------------------------------------- zenoh threads
    def _enqueue(self, kind: str, sample: Any) -> None:
        self.counters.receive()
        payload = sample.payload.to_bytes()
        if not self._q.put((kind, str(sample.key_expr), payload), len(payload), self._put_timeout):
            self.counters.drop("overload", f"ingest queue full for {self._put_timeout} s")

    # ---------------------------------------------------------------- worker
    def _run(self) -> None:
        last_trim = time.monotonic()
        while True:
            item = self._q.get()
            if item is _STOP:
                return
            now = time.monotonic()
            if now - last_trim > TRIM_SECONDS:
                release_memory()
                last_trim = now
            kind, key, payload = item
            try:
                if kind == "descriptor":
                    self._descriptor(payload)
                else:
                    self._estimates(key, payload)
            except Exception as exc:  # the worker must survive any single bad message
                self.counters.drop("internal_error", f"{type(exc).__name__}: {exc}")
                log.exception("error while handling a message on %s", key)

    def _descriptor(self, payload: bytes) -> None:
        try:
            d = FilterDescriptor.model_validate_json(payload)
        except ValidationError as exc:
            self.counters.drop("bad_descriptor", str(exc).splitlines()[0])
            return
        with self.lock:
            new = d.fleet not in self.monitor.fleets
            try:
                self.monitor.add_descriptor(d)
            except ValueError as exc:
                self.counters.drop("bad_descriptor", str(exc))
                return
            if new:
                self._restore(self.monitor.fleets[d.fleet])
            changes = self._commit([])
        self._announce([], changes)
        self.counters.process()
        waiting = self._orphans.pop(d.fleet, None)
        if waiting:
            self._replay(sorted(waiting, key=lambda b: (b.step, b.filter_id)))

    def _replay(self, batches: list[EstimateArrays]) -> None:
        """Batches that overtook their descriptors, all at once (Monitor.ingest_many).

        Those whose descriptor is still missing (descriptors come one by one) wait again;
        dropping them here lost batches whenever they overtook their own descriptor (seen in
        CI as unknown_filter drops).
        """
        t0 = time.perf_counter()
        with self.lock:
            diagnoses, rejected = self.monitor.ingest_many(batches)
            changes = self._commit(diagnoses)
        self._timed(t0, diagnoses, sum(b.ship_ids.size for b in batches))
        self.counters.process(len(batches) - len(rejected))
        for b, r in rejected:
            if r.reason in ("unknown_fleet", "unknown_filter"):
                orphans = self._orphans[b.fleet]
                if len(orphans) == orphans.maxlen:
                    self.counters.drop(r.reason, f"{r} (more than {orphans.maxlen} waiting)")
                orphans.append(b)
            else:
                self.counters.drop(r.reason, str(r))
        self._announce(diagnoses, changes)

    def _estimates(self, key: str, payload: bytes) -> None:
        try:
            b = decode_estimates(payload)
        except DecodeError as exc:
            self.counters.drop(exc.reason, str(exc))
            return
        parts = key.split("/")
        if len(parts) != 5 or parts[1] != b.fleet or parts[3] != str(b.filter_id):
            self.counters.drop("key_mismatch", f"payload of {b.fleet}/{b.filter_id} on {key}")
            return
        self._ingest(b)

    def _ingest(self, b: EstimateArrays) -> None:
        t0 = time.perf_counter()
        try:
            with self.lock:
                diagnoses = self.monitor.ingest(b)
                changes = self._commit(diagnoses)
        except Rejected as r:
            if r.reason in ("unknown_fleet", "unknown_filter"):
                self._ask_descriptor(b.fleet, b.filter_id)
                orphans = self._orphans[b.fleet]
                if len(orphans) == orphans.maxlen:
                    self.counters.drop(r.reason, f"{r} (more than {orphans.maxlen} waiting)")
                orphans.append(b)
                return
            self.counters.drop(r.reason, str(r))
            return
        self._timed(t0, diagnoses, b.ship_ids.size)
        self.counters.process()
        self._announce(diagnoses, changes)

    def _timed(self, t0: float, diagnoses: list[Diagnosis], n_samples: int) -> None:
        dt = time.perf_counter() - t0
        (self.window_seconds if diagnoses else self.step_seconds).observe(dt)
        self.sample_rate.add(n_samples)

    # ---------------------------------------------------------------- persistence
    def _restore(self, fm: FleetMonitor) -> None:
        """A fleet seen for the first time since start: its saved options and calibration."""
        saved = self.store.config(fm.fleet)
        if saved is not None:
            try:
                fm.reconfigure(MonitorConfig.from_dict(saved))
            except (TypeError, ValueError) as exc:
                log.warning("fleet %s: saved configuration ignored: %s", fm.fleet, exc)
        cal = self.store.latest_calibration(fm.fleet)
        latest = self.store.latest(fm.fleet)
        if cal is not None:
            try:
                ok = fm.restore_state(cal[1], None if latest is None else latest.status)
            except Exception as exc:  # a state of an older build: calibrate anew
                log.warning("fleet %s: saved calibration unreadable: %s", fm.fleet, exc)
                ok = False
            if ok:
                self._saved_cal[fm.fleet] = fm.calibration
                log.info("fleet %s: calibration of steps %s restored", fm.fleet, fm.ref_steps)
            else:
                log.info("fleet %s: saved calibration does not fit; calibrating", fm.fleet)
        if latest is not None:
            fm.resume(latest)

    def _commit(self, diagnoses: list[Diagnosis]) -> list[StatusChange]:
        """Store reports, status changes and new calibrations (caller holds the lock)."""
        for d in diagnoses:
            self.store.add(d)
            self.windows_total[d.fleet] += 1
        changes: list[StatusChange] = []
        for fleet, fm in self.monitor.fleets.items():
            ev = fm.take_events()
            for c in ev:
                self.store.add_transition(
                    c.fleet,
                    c.filter_id,
                    c.window_index,
                    c.window_end,
                    c.previous,
                    c.status,
                    c.raised_by,
                    c.summary,
                )
                if c.status == "faulty":
                    self.alarms_total[fleet] += 1
            changes += ev
            if fm.calibration is not None and self._saved_cal.get(fleet) is not fm.calibration:
                self.store.add_calibration(
                    fleet, fm.cfg.calibration_key(), fm.calibration, fm.export_state()
                )
                self._saved_cal[fleet] = fm.calibration
                release_memory()
        touched = {d.fleet for d in diagnoses} | {c.fleet for c in changes}
        touched |= {f for f in self.monitor.fleets if (f, None) not in self._health_lists}
        for fleet in touched:
            fm = self.monitor.fleets[fleet]
            models = [fm.health(l) for l in range(fm.n_filters)]
            bodies = [h.model_dump_json().encode() for h in models]
            lists: dict[tuple[str, str | None], bytes] = {
                (fleet, st): b"[" + b",".join(b for h, b in zip(models, bodies, strict=True)
                                              if st is None or h.status == st) + b"]"
                for st in (None, "calibrating", "healthy", "faulty")
            }  # fmt: skip
            with self._health_lock:
                self._health_lists.update(lists)
                for h, body in zip(models, bodies, strict=True):
                    self._health[health_key(fleet, h.filter_id)] = body
        return changes

    def health_json(self, fleet: str, status: str | None = None) -> bytes | None:
        """The JSON list of the fleet's filters' health (those with ``status``), as last
        published: what ``GET .../filters`` answers without serialising anything."""
        with self._health_lock:
            return self._health_lists.get((fleet, status))

    def health_one(self, fleet: str, filter_id: int) -> bytes | None:
        """One filter's health JSON as last published (what the queryable answers)."""
        with self._health_lock:
            return self._health.get(health_key(fleet, filter_id))

    def _announce(self, diagnoses: list[Diagnosis], changes: list[StatusChange]) -> None:
        """Publish (Zenoh, SSE) what _commit stored; outside the monitor's lock."""
        for d in diagnoses:
            self._publish_alarms(d)
            self.hub.publish("window", d.fleet, window_event(d))
            if self._on_diagnosis is not None:
                self._on_diagnosis(d)
        for c in changes:
            self.hub.publish("status", c.fleet, c)
        session = self._session
        if session is None:
            return
        fleets = {d.fleet for d in diagnoses} | {c.fleet for c in changes}
        with self._health_lock:
            items = [(k, v) for k, v in self._health.items() if k.split("/")[1] in fleets]
        for key, body in items:
            session.put(key, body)

    def mutate(self, fn: Callable[[], _T]) -> _T:
        """Run ``fn`` under the monitor's lock, then store and publish what it changed
        (the API's recalibration and configuration changes)."""
        with self.lock:
            out = fn()
            changes = self._commit([])
        self._announce([], changes)
        return out

    def _on_health_query(self, query: Any) -> None:
        """Answer ``fdi/{fleet}/health/**`` from the published health (Zenoh thread)."""
        import zenoh

        with self._health_lock:
            items = list(self._health.items())
        for key, body in items:
            if zenoh.KeyExpr(key).intersects(query.key_expr):
                query.reply(key, body)

    def _ask_descriptor(self, fleet: str, filter_id: int) -> None:
        now = time.monotonic()
        if now - self._asked.get((fleet, filter_id), -1e9) < 5.0:
            return
        self._asked[(fleet, filter_id)] = now
        threading.Thread(
            target=self._query_descriptors, args=(descriptor_key(fleet, filter_id),), daemon=True
        ).start()

    def _query_descriptors(self, selector: str) -> None:
        session = self._session
        if session is None:
            return
        try:
            for reply in session.get(selector, timeout=2.0):
                if reply.ok is not None:
                    self._enqueue_bytes("descriptor", reply.ok.payload.to_bytes())
        except Exception as exc:  # a closed session or an unreachable peer: just log it
            log.info("descriptor query %s failed: %s", selector, exc)

    def _enqueue_bytes(self, kind: str, payload: bytes) -> None:
        self.counters.receive()
        if not self._q.put((kind, "", payload), len(payload), self._put_timeout):
            self.counters.drop("overload", "ingest queue full")

    def _publish_alarms(self, d: Diagnosis) -> None:
        session = self._session
        if session is None or not d.alarm:
            return
        for l in d.isolated:
            ev = AlarmEvent(
                fleet=d.fleet,
                filter_id=l,
                window_index=d.window_index,
                window_end=d.window_end,
                status="faulty",
                raised_by=[r for r in d.raised_by if r.endswith(f":{l}") or r == "global"],
                summary=d.summary,
            )
            session.put(alarms_key(d.fleet, l), ev.model_dump_json())
            self.hub.publish("alarm", d.fleet, ev)
        if not d.isolated:
            ev = AlarmEvent(
                fleet=d.fleet,
                filter_id=-1,
                window_index=d.window_index,
                window_end=d.window_end,
                status="faulty",
                raised_by=d.raised_by,
                summary=d.summary,
            )
            session.put(alarms_key(d.fleet, "unisolated"), ev.model_dump_json())
            self.hub.publish("alarm", d.fleet, ev)


def window_event(d: Diagnosis) -> dict[str, Any]:
    """The compact form of a window's report on the event stream (the dashboard's feed)."""
    return {
        "fleet": d.fleet,
        "window_index": d.window_index,
        "window_end": d.window_end,
        "alarm": d.alarm,
        "isolated": d.isolated,
        "raised_by": d.raised_by,
        "status": d.status,
        "summary": d.summary,
        "bank": [
            {"filter_id": r.filter_id, "statistic": r.statistic, "threshold": r.threshold}
            for r in d.bank
        ],
    }
