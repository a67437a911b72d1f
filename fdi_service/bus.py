"""Zenoh side of the service: subscribe, decode, hand to the monitor; publish alarms.

Zenoh callbacks only copy the payload into a bounded queue; one worker thread decodes,
validates and feeds the monitor, so a slow test never runs on Zenoh's threads. When the queue
is full the callback waits (back-pressure through Zenoh to the publisher) up to
``put_timeout`` seconds, then drops the message and counts it as ``overload``.

Malformed messages are counted under ``dropped`` by reason, logged once per reason, and
dropped; they never stop the worker. Estimates that arrive before their filter's descriptor
(Zenoh orders messages per key, not across keys) wait in a bounded buffer per fleet and are
replayed, in step order, when the descriptor comes; the service asks for it by a query.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import defaultdict, deque
from collections.abc import Callable
from typing import Any

from pydantic import ValidationError

from .monitor import Monitor, Rejected
from .schema import (
    AlarmEvent,
    DecodeError,
    Diagnosis,
    EstimateArrays,
    FilterDescriptor,
    alarms_key,
    decode_estimates,
    descriptor_key,
)
from .store import ReportStore

log = logging.getLogger(__name__)

_STOP = object()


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
        put_timeout: float = 5.0,
        orphan_limit: int = 1_000,
        on_diagnosis: Callable[[Diagnosis], None] | None = None,
    ) -> None:
        self.conf = conf
        self.fleet = fleet
        self.monitor = monitor
        self.store = store
        self.counters = IngestCounters()
        self.lock = threading.RLock()  # guards the monitor (worker writes, API reads)
        self._q: queue.Queue[Any] = queue.Queue(maxsize=queue_size)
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
        ]
        self._worker = threading.Thread(target=self._run, name="fdi-ingest", daemon=True)
        self._worker.start()
        self._query_descriptors(f"fleet/{f}/filters/*/descriptor")

    def stop(self) -> None:
        if self._worker is not None:
            self._q.put(_STOP)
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
        return self._q.qsize()

    # ---------------------------------------------------------------- zenoh threads
    def _enqueue(self, kind: str, sample: Any) -> None:
        self.counters.receive()
        try:
            item = (kind, str(sample.key_expr), sample.payload.to_bytes())
            self._q.put(item, timeout=self._put_timeout)
        except queue.Full:
            self.counters.drop("overload", f"ingest queue full for {self._put_timeout} s")

    # ---------------------------------------------------------------- worker
    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is _STOP:
                return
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
            try:
                self.monitor.add_descriptor(d)
            except ValueError as exc:
                self.counters.drop("bad_descriptor", str(exc))
                return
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
        with self.lock:
            diagnoses, rejected = self.monitor.ingest_many(batches)
        self.counters.process(len(batches) - len(rejected))
        for b, r in rejected:
            if r.reason in ("unknown_fleet", "unknown_filter"):
                orphans = self._orphans[b.fleet]
                if len(orphans) == orphans.maxlen:
                    self.counters.drop(r.reason, f"{r} (more than {orphans.maxlen} waiting)")
                orphans.append(b)
            else:
                self.counters.drop(r.reason, str(r))
        self._handle(diagnoses)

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
        try:
            with self.lock:
                diagnoses = self.monitor.ingest(b)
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
        self.counters.process()
        self._handle(diagnoses)

    def _handle(self, diagnoses: list[Diagnosis]) -> None:
        for d in diagnoses:
            self.store.add(d)
            self._publish_alarms(d)
            if self._on_diagnosis is not None:
                self._on_diagnosis(d)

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
        try:
            self._q.put((kind, "", payload), timeout=self._put_timeout)
        except queue.Full:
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
