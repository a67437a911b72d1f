"""The service's runtime: the ingest queue and its worker, the monitor behind its lock, the
commit of every result to SQLite, the restore of a fleet's saved state, and the read model
that the HTTP API and the transport answer from (its snapshots: :mod:`.readmodel`).

Transports (:mod:`fdi_service.bus` for Zenoh) only hand raw messages to :meth:`submit` and
publish what the runtime gives their :class:`Outbox`; one worker thread decodes, validates
and feeds the monitor, so a slow test never runs on a transport's threads. Malformed messages
are counted under ``dropped`` by reason, logged once per reason, and dropped; they never stop
the worker. Estimates that arrive before their filter's descriptor (Zenoh orders messages per
key, not across keys) wait in a bounded buffer per fleet and are replayed, in step order, when
the descriptor comes; the runtime asks the transport for it.

Persistence: a window's report and its status changes are written to SQLite before the
monitor's lock is released, so the HTTP API never shows a report the file does not have.
A new calibration is saved with its options; when a fleet reappears after a restart, its
saved options, calibration, window count and statuses are restored.

Out (the documentation's "Zenoh key space"), through the outbox:

- ``fdi/{fleet}/alarms/{filter}`` -- an AlarmEvent for every window that isolates the filter
  (``fdi/{fleet}/alarms/unisolated`` when no filter is isolated);
- ``fdi/{fleet}/alarms/notice`` -- a FleetNotice: a changed descriptor held or confirmed, a
  second source on a filter, a source's takeover;
- ``fdi/{fleet}/health/{filter}`` -- the filter's FilterHealth after every window and every
  status change (the transport's queryable answers from :meth:`health_items`).
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import threading
import time
import uuid
from collections import defaultdict, deque
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Protocol, TypeVar

import numpy as np
import numpy.typing as npt
from pydantic import ValidationError

from .events import EventHub
from .ingest import TRIM_SECONDS, IngestCounters, IngestQueue, release_memory
from .metrics import Histogram, RateWindow
from .monitor import FleetMonitor, Monitor, MonitorConfig, Phase, Rejected
from .readmodel import FleetView, fleet_problems, fleet_view, window_event
from .schema import (
    AlarmEvent,
    DecodeError,
    Diagnosis,
    EstimateArrays,
    FilterDescriptor,
    FleetNotice,
    StatusChange,
    alarms_key,
    decode_estimates,
    descriptor_key,
    estimates_key,
    health_key,
    parse_estimates_key,
)
from .store import ReportStore

if TYPE_CHECKING:
    from .deployment import Deployment

__all__ = ["FleetView", "Outbox", "ServiceRuntime", "window_event"]

log = logging.getLogger(__name__)

_STOP = object()
_T = TypeVar("_T")


class Outbox(Protocol):
    """Where the runtime publishes (a transport's session)."""

    def put(self, key: str, body: bytes | str) -> None: ...


class ServiceRuntime:
    """The ingest queue and worker, the monitor, persistence, health cache and read model.

    Parameters
    ----------
    monitor, store : Monitor, ReportStore
    queue_size : int
        Ingest queue bound [messages].
    queue_bytes : int
        Ingest queue bound [bytes of payload].
    put_timeout : float
        How long a message waits for room in a full queue [s].
    orphan_limit : int
        Estimates kept per fleet while their descriptor is missing [batches].
    max_fleets : int
        Most fleets known at once, monitored or waiting for descriptors; messages of
        further fleets are dropped, counted as ``too_many_fleets``.
    on_diagnosis : callable, optional
        Called (in the worker thread) with each new diagnosis after it is stored.
    hub : EventHub, optional
        The server-sent events hub (a new one by default).
    """

    def __init__(
        self,
        monitor: Monitor,
        store: ReportStore,
        *,
        queue_size: int = 10_000,
        queue_bytes: int = 64 << 20,
        put_timeout: float = 5.0,
        orphan_limit: int = 1_000,
        max_fleets: int = 64,
        on_diagnosis: Callable[[Diagnosis], None] | None = None,
        hub: EventHub | None = None,
    ) -> None:
        self.monitor = monitor
        self.store = store
        self.max_fleets = max_fleets
        self.hub = hub or EventHub()
        self.instance = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.counters = IngestCounters()
        self.queue_size = queue_size
        self.queue_bytes = queue_bytes
        self.step_seconds = Histogram()  # handling of a batch that closed no window
        self.window_seconds = Histogram()  # handling of a batch that closed a window
        self.sample_rate = RateWindow()  # (filter, ship) samples ingested per second
        self.alarms_total: dict[str, int] = defaultdict(int)
        self.windows_total: dict[str, int] = defaultdict(int)
        #: where results are published; None: nowhere (set by the transport)
        self.outbox: Outbox | None = None
        #: asks the transport for the descriptors on a key expression (set by the transport)
        self.request_descriptor: Callable[[str], None] = lambda _selector: None
        self._saved_cal: dict[str, object] = {}
        #: notices taken from the fleets under the lock, published by _announce
        self._notices: deque[FleetNotice] = deque()
        # health of every filter as published (the queryable answers from it, never waiting
        # for the worker's lock)
        self._health: dict[str, bytes] = {}
        self._health_lists: dict[tuple[str, str | None], bytes] = {}
        self._health_lock = threading.Lock()
        self._lock = threading.RLock()  # guards the monitor (worker writes, API reads)
        self._q = IngestQueue(queue_size, queue_bytes)
        self._put_timeout = put_timeout
        self._on_diagnosis = on_diagnosis
        self._worker: threading.Thread | None = None
        # estimates that overtook their filter's descriptor wait here (bounded) for it
        self._orphans: dict[str, deque[EstimateArrays]] = defaultdict(
            lambda: deque(maxlen=orphan_limit)
        )
        #: this process's part in a sharded deployment (:mod:`.deployment`); None: alone
        self.deployment: Deployment | None = None
        #: batches an aggregator left to its shards (calibrated fleets), not decoded
        self.left_to_shards = 0
        #: asks the transport to subscribe to the estimate batches or not (set by the
        #: transport; an aggregator's, on the worker thread: :meth:`_follow_estimates`)
        self.estimates_wanted: Callable[[bool], None] | None = None
        #: whether the transport brings this process the estimate batches
        self.receives_estimates = True

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> None:
        """Start the worker thread."""
        self._worker = threading.Thread(target=self._run, name="fdi-ingest", daemon=True)
        self._worker.start()

    def stop(self) -> None:
        """Let the worker finish what is queued before the stop, then end it."""
        if self._worker is not None:
            self._q.put_nowait(_STOP)
            self._worker.join(timeout=10)
            self._worker = None

    @property
    def queue_depth(self) -> int:
        return len(self._q)

    @property
    def queued_bytes(self) -> int:
        return self._q.bytes

    def submit(self, kind: str, key: str, payload: bytes) -> None:
        """Queue one raw message (``kind`` "estimates" or "descriptor", its key); called on a
        transport's threads. Waits for room up to the put timeout, else counts an overload."""
        self.counters.receive(len(payload) if kind == "estimates" else 0)
        if not self._q.put((kind, key, payload), len(payload), self._put_timeout):
            self.counters.drop("overload", f"ingest queue full for {self._put_timeout} s")

    # ---------------------------------------------------------------- read model
    def fleet_names(self) -> list[str]:
        with self._lock:
            return sorted(self.monitor.fleets)

    def knows(self, fleet: str) -> bool:
        """Whether the fleet is monitored now or has saved reports."""
        with self._lock:
            if fleet in self.monitor.fleets:
                return True
        return fleet in self.store.fleets()

    def problems(self) -> list[str]:
        """What makes the service's health degraded: a store that refuses writes (or lost
        some), changed descriptors held, fleets whose calibration failed, and filters no test
        covers (one line each)."""
        out: list[str] = [] if self.deployment is None else self.deployment.problems()
        st = self.store.status()
        if st["error"] is not None or st["lost"]:
            out.append(
                f"store: {st['error'] or 'takes writes again'}; {st['queued']} writes wait in "
                f"memory, {st['lost']} reports lost beyond the bound"
            )
        with self._lock:
            for name, fm in sorted(self.monitor.fleets.items()):
                out.extend(fleet_problems(name, fm))
        return out

    def views(self) -> list[FleetView]:
        """Every fleet's view, by name."""
        with self._lock:
            return [fleet_view(fm) for _, fm in sorted(self.monitor.fleets.items())]

    def view(self, fleet: str) -> FleetView | None:
        """The fleet's view, or None if it is not monitored."""
        with self._lock:
            fm = self.monitor.fleets.get(fleet)
            return None if fm is None else fleet_view(fm)

    def tracks(self, fleet: str, ship: int | None) -> dict[int, npt.NDArray[np.float64]] | None:
        """The fleet's recent fused tracks (FleetMonitor.fused_tracks), or None."""
        with self._lock:
            fm = self.monitor.fleets.get(fleet)
            return None if fm is None else fm.fused_tracks(ship)

    def health_json(self, fleet: str, status: str | None = None) -> bytes | None:
        """The JSON list of the fleet's filters' health (those with ``status``), as last
        published: what ``GET .../filters`` answers without serialising anything."""
        with self._health_lock:
            return self._health_lists.get((fleet, status))

    def health_one(self, fleet: str, filter_id: int) -> bytes | None:
        """One filter's health JSON as last published (what the queryable answers)."""
        with self._health_lock:
            return self._health.get(health_key(fleet, filter_id))

    def health_items(self) -> list[tuple[str, bytes]]:
        """Every filter's health key and JSON as last published."""
        with self._health_lock:
            return list(self._health.items())

    # ---------------------------------------------------------------- commands
    def recalibrate(
        self, fleet: str, start_step: int | None, steps: int | None
    ) -> tuple[int, int, Phase]:
        """Calibrate the fleet anew (FleetMonitor.recalibrate), save its options; returns the
        period's first step and length and the fleet's phase. KeyError: unknown fleet;
        ValueError: a start in the past."""

        def apply() -> tuple[int, int, Phase]:
            fm = self.monitor.fleets[fleet]
            start, n = fm.recalibrate(start_step=start_step, steps=steps)
            self.store.set_config(fleet, fm.cfg.as_dict())
            return start, n, fm.phase

        return self.mutate(apply)

    def reconfigure(
        self, fleet: str, change: Callable[[MonitorConfig], MonitorConfig]
    ) -> tuple[MonitorConfig, bool]:
        """Give the fleet the options ``change`` makes of its current ones, save them;
        returns them and whether they started a recalibration. KeyError: unknown fleet."""

        def apply() -> tuple[MonitorConfig, bool]:
            fm = self.monitor.fleets[fleet]
            new = change(fm.cfg)
            recal = fm.reconfigure(new)
            self.store.set_config(fleet, new.as_dict())
            return new, recal

        return self.mutate(apply)

    def mutate(self, fn: Callable[[], _T]) -> _T:
        """Run ``fn`` under the monitor's lock, then store and publish what it changed."""
        with self._lock:
            out = fn()
            changes = self._commit([])
        self._announce([], changes)
        return out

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
                elif kind == "estimates":
                    self._estimates(key, payload)
                elif self.deployment is not None:
                    self.deployment.handle(kind, key, payload)
            except Exception as exc:  # the worker must survive any single bad message
                self.counters.drop("internal_error", f"{type(exc).__name__}: {exc}")
                log.exception("error while handling a message on %s", key)
            self._follow_estimates()

    def _follow_estimates(self) -> None:
        """An aggregator needs the estimate batches only while some fleet has no calibration
        (its reference period, a recalibration, a new fleet), or comes in slices the shards
        do not take (until the publisher puts that right): once every fleet is monitored,
        the shards take them, and the transport stops bringing them to this host (the whole
        stream, which with ship-slice keys no shard receives). Called on the worker after
        each message; the transport is told only when the answer changes."""
        dep, tell = self.deployment, self.estimates_wanted
        if tell is None or dep is None or dep.role.kind != "aggregator":
            return
        fleets = self.monitor.fleets
        want = not fleets or any(
            fm.phase != "monitoring" or fm.slices_mismatch for fm in fleets.values()
        )  # a wrong slicing is watched until it is put right
        if want != self.receives_estimates:
            self.receives_estimates = want
            tell(want)

    def _descriptor(self, payload: bytes) -> None:
        try:
            d = FilterDescriptor.model_validate_json(payload)
        except ValidationError as exc:
            self.counters.drop("bad_descriptor", str(exc).splitlines()[0])
            return
        with self._lock:
            new = d.fleet not in self.monitor.fleets
            if not self._room_for(d.fleet):
                return
            try:
                self.monitor.add_descriptor(d)
            except ValueError as exc:
                self.counters.drop("bad_descriptor", str(exc))
                return
            if new:
                self._restore(self.monitor.fleets[d.fleet])
            changes = self._commit([])
        self._announce([], changes)
        if new and self.deployment is not None:
            self.deployment.fleet_added(d.fleet)
        self.counters.process()
        waiting = self._orphans.pop(d.fleet, None)
        if waiting:
            self._replay(sorted(waiting, key=lambda b: (b.step, b.filter_id)))

    def _room_for(self, fleet: str) -> bool:
        """Whether ``fleet`` is known (monitored, or its batches wait for descriptors) or
        one more fleet keeps within ``max_fleets``; else the message is dropped and counted
        as ``too_many_fleets``: a peer that invents fleet names must not grow the service."""
        if fleet in self.monitor.fleets or fleet in self._orphans:
            return True
        if len(self.monitor.fleets.keys() | self._orphans.keys()) < self.max_fleets:
            return True
        self.counters.drop(
            "too_many_fleets",
            f"fleet {fleet}: {len(self.monitor.fleets)} fleets monitored and "
            f"{len(self._orphans)} waiting for descriptors, at the bound of "
            f"{self.max_fleets} (--max-fleets)",
        )
        return False

    def _stash(self, b: EstimateArrays, r: Rejected) -> bool:
        """Keep batch ``b`` of a fleet or filter whose descriptor has not come yet (True),
        within the fleets' bound (:meth:`_room_for`)."""
        if not self._room_for(b.fleet):
            return False
        orphans = self._orphans[b.fleet]
        if len(orphans) == orphans.maxlen:
            self.counters.drop(r.reason, f"{r} (more than {orphans.maxlen} waiting)")
        orphans.append(b)
        return True

    def _replay(self, batches: list[EstimateArrays]) -> None:
        """Batches that overtook their descriptors, all at once (Monitor.ingest_many).

        Those whose descriptor is still missing (descriptors come one by one) wait again;
        dropping them here lost batches whenever they overtook their own descriptor (seen in
        CI as unknown_filter drops).
        """
        t0 = time.perf_counter()
        with self._lock:
            diagnoses, rejected = self.monitor.ingest_many(batches)
            changes = self._commit(diagnoses)
        self._timed(t0, diagnoses, sum(b.ship_ids.size for b in batches))
        self.counters.process(len(batches) - len(rejected))
        for b, r in rejected:
            if r.reason in ("unknown_fleet", "unknown_filter"):
                self._stash(b, r)
            else:
                self.counters.drop(r.reason, str(r))
        self._announce(diagnoses, changes)

    def _estimates(self, key: str, payload: bytes) -> None:
        dep = self.deployment
        keep = None
        if dep is not None and dep.role.shard is not None:
            keep = dep.role.shard.mine
        elif dep is not None and dep.role.kind == "aggregator":
            at = parse_estimates_key(key)
            fm = None if at is None else self.monitor.fleets.get(at[0])
            if at is not None and fm is not None and fm.phase == "monitoring":  # lock-free read
                self.left_to_shards += 1
                self.counters.process()
                agg = fm.aggregator
                if agg is not None and agg.slices.changes(at[1], at[3]):  # rare: under the lock
                    with self._lock:
                        fm.note_slicing(at[1], at[3])
                        changes = self._commit([])
                    self._announce([], changes)
                return
        try:
            b = decode_estimates(payload, keep)
        except DecodeError as exc:
            self.counters.drop(exc.reason, str(exc))
            return
        if key != estimates_key(b.fleet, b.filter_id, b.slice_index, b.slice_count):
            what = f"{b.fleet}/{b.filter_id} slice {b.slice_index} of {b.slice_count}"
            self.counters.drop("key_mismatch", f"payload of {what} on {key}")
            return
        self._ingest(b)

    def _ingest(self, b: EstimateArrays) -> None:
        t0 = time.perf_counter()
        try:
            with self._lock:
                diagnoses = self.monitor.ingest(b)
                changes = self._commit(diagnoses)
        except Rejected as r:
            if r.reason in ("unknown_fleet", "unknown_filter"):
                if self._stash(b, r):
                    self.request_descriptor(descriptor_key(b.fleet, b.filter_id))
                return
            self.counters.drop(r.reason, str(r))
            fm = self.monitor.fleets.get(b.fleet)
            if fm is not None and fm.notices:  # a second source: said at once
                with self._lock:
                    changes = self._commit([])
                self._announce([], changes)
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
        noticed: set[str] = set()
        for fleet, fm in self.monitor.fleets.items():
            notices = fm.take_notices()
            if notices:
                self._notices.extend(notices)
                noticed.add(fleet)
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
        if self.deployment is not None:
            for fm in self.monitor.fleets.values():
                self.deployment.committed(fm)
        touched = {d.fleet for d in diagnoses} | {c.fleet for c in changes} | noticed
        touched |= {f for f in self.monitor.fleets if (f, None) not in self._health_lists}
        for fleet in touched:
            fm = self.monitor.fleets[fleet]
            models = [fm.health(l) for l in range(fm.n_filters)]
            bodies = [h.model_dump_json().encode() for h in models]
            lists: dict[tuple[str, str | None], bytes] = {
                (fleet, st): b"[" + b",".join(b for h, b in zip(models, bodies, strict=True)
                                              if st is None or h.status == st) + b"]"
                for st in (None, "calibrating", "healthy", "faulty", "unmonitored")
            }  # fmt: skip
            with self._health_lock:
                self._health_lists.update(lists)
                for h, body in zip(models, bodies, strict=True):
                    self._health[health_key(fleet, h.filter_id)] = body
        return changes

    @contextlib.contextmanager
    def locked(self) -> Iterator[None]:
        """The monitor's lock (the deployment's messages change the monitor under it)."""
        with self._lock:
            yield

    def committed(self, diagnoses: list[Diagnosis]) -> None:
        """Store and publish what a deployment's message made (diagnoses, status changes)."""
        with self._lock:
            changes = self._commit(diagnoses)
        self._announce(diagnoses, changes)

    def publish_health(self) -> None:
        """Put every filter's health as last published (a standby that takes over)."""
        out = self.outbox
        if out is None:
            return
        for key, body in self.health_items():
            out.put(key, body)

    def publish_alarms(self, d: Diagnosis) -> None:
        """Put the alarms of window ``d`` (a standby that takes over puts those the failed
        active aggregator had not)."""
        self._publish_alarms(d, force=True)

    def _announce(self, diagnoses: list[Diagnosis], changes: list[StatusChange]) -> None:
        """Publish (Zenoh, SSE) what _commit stored; outside the monitor's lock."""
        for d in diagnoses:
            self._publish_alarms(d)
            self.hub.publish("window", d.fleet, window_event(d))
            if self.deployment is not None:
                self.deployment.announced(d)
            if self._on_diagnosis is not None:
                self._on_diagnosis(d)
        for c in changes:
            self.hub.publish("status", c.fleet, c)
        notices = []
        while self._notices:
            notices.append(self._notices.popleft())
        standby = self.deployment is not None and not self.deployment.active
        for n in notices:
            self.hub.publish("notice", n.fleet, n)
            if self.outbox is not None and not standby:
                self.outbox.put(alarms_key(n.fleet, "notice"), n.model_dump_json())
        out = self.outbox
        if out is None or standby:
            return
        fleets = {d.fleet for d in diagnoses} | {c.fleet for c in changes}
        with self._health_lock:
            items = [(k, v) for k, v in self._health.items() if k.split("/")[1] in fleets]
        for key, body in items:
            out.put(key, body)

    def _publish_alarms(self, d: Diagnosis, force: bool = False) -> None:
        out = self.outbox
        if out is None or not d.alarm:
            return
        standby = self.deployment is not None and not self.deployment.active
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
            if not standby or force:
                out.put(alarms_key(d.fleet, l), ev.model_dump_json())
            if not force:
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
            if not standby or force:
                out.put(alarms_key(d.fleet, "unisolated"), ev.model_dump_json())
            if not force:
                self.hub.publish("alarm", d.fleet, ev)
