"""Zenoh side of the service: subscribe and hand the raw messages to the runtime; publish what
it gives out; answer health queries; announce the service.

In: ``fleet/{fleet}/filters/*/estimates`` (and its slices, ``.../estimates/{S}/{s}``; a
shard K of N only slice K of N) and ``.../descriptor`` (and the descriptors' queryable,
asked when estimates come without one). Out (:class:`~fdi_service.runtime.ServiceRuntime`
decides what): ``fdi/{fleet}/alarms/{filter}``, ``fdi/{fleet}/health/{filter}``; a queryable on
``fdi/{fleet}/health/**`` answered from the published health; a liveliness token
``fdi/services/{instance}`` while the service runs, and a queryable
``fdi/services/{instance}/ingest`` with its queue's depth (publishers pace on it). Zenoh
callbacks only copy the payload into the runtime's bounded queue
(:meth:`ServiceRuntime.submit`).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Any

from .cluster.shards import ShardSpec
from .deployment import (
    Deployment,
    aggregator_token,
    calibration_key,
    partials_key,
    shard_token,
    windows_key,
)
from .runtime import ServiceRuntime
from .schema import estimates_key, ingest_key, liveliness_key

__all__ = ["ZenohBus", "estimate_subscriptions"]

log = logging.getLogger(__name__)
#: least time between two queries for the same descriptor [s]
ASK_EVERY = 5.0


def estimate_subscriptions(fleet: str, shard: ShardSpec | None) -> list[str]:
    """The key expressions a service subscribes to for ``fleet``'s estimate batches: every
    batch and every slice of one (``fleet/{fleet}/filters/*/estimates/**``); shard K of N
    the whole batches and slice K of N only, so that the routers send it none of the other
    shards' slices (a publisher's ``--slices N``)."""
    if shard is None or shard.count == 1:
        return [f"{estimates_key(fleet, '*')}/**"]
    return [estimates_key(fleet, "*"), estimates_key(fleet, "*", shard.index, shard.count)]


class ZenohBus:
    """The service's Zenoh session, subscribers, queryable and liveliness token.

    Parameters
    ----------
    conf : zenoh.Config
        Ready configuration (built at the CLI edge).
    fleet : str
        Fleet to monitor, or ``*`` for all.
    runtime : ServiceRuntime
        Where messages go and what is published comes from.
    """

    def __init__(self, conf: Any, fleet: str, runtime: ServiceRuntime) -> None:
        self.conf = conf
        self.fleet = fleet
        self.runtime = runtime
        self._session: Any = None
        self._entities: list[Any] = []
        #: the subscribers of the estimate batches (estimate_subscriptions); none while an
        #: aggregator's fleets are all calibrated (ServiceRuntime._follow_estimates)
        self._estimates: list[Any] = []
        self._asked: dict[str, float] = {}

    def start(self) -> None:
        """Open the session, start the runtime's worker, ask for the fleet's descriptors."""
        import zenoh

        self._session = zenoh.open(self.conf)
        f, rt = self.fleet, self.runtime
        self._want_estimates(True)
        self._entities = [
            self._session.declare_subscriber(
                f"fleet/{f}/filters/*/descriptor", lambda s: self._submit("descriptor", s)
            ),
            self._session.declare_queryable(f"fdi/{f}/health/**", self._on_health_query),
            self._session.declare_queryable(ingest_key(rt.instance), self._on_ingest_query),
            self._session.liveliness().declare_token(liveliness_key(rt.instance)),
        ]
        if rt.deployment is not None:
            self._entities += self._cluster(rt.deployment)
        rt.outbox = self._session
        rt.request_descriptor = self._ask_descriptor
        rt.estimates_wanted = self._want_estimates
        rt.start()
        self._query_descriptors(f"fleet/{f}/filters/*/descriptor")

    def stop(self) -> None:
        """Stop the runtime's worker, then close the session."""
        self.runtime.stop()
        self.runtime.outbox = None
        self.runtime.estimates_wanted = None
        for e in self._entities + self._estimates:
            e.undeclare()
        self._entities, self._estimates = [], []
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> ZenohBus:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _want_estimates(self, on: bool) -> None:
        """Subscribe to the estimate batches, or undeclare those subscribers (the worker
        thread's call, or start's)."""
        session, rt = self._session, self.runtime
        if on and not self._estimates and session is not None:
            shard = None if rt.deployment is None else rt.deployment.role.shard
            self._estimates = [
                session.declare_subscriber(key, lambda s: self._submit("estimates", s))
                for key in estimate_subscriptions(self.fleet, shard)
            ]
            log.info("subscribed to the estimate batches of fleet %s", self.fleet)
        elif not on and self._estimates:
            for sub in self._estimates:
                sub.undeclare()
            self._estimates = []
            log.info("every fleet calibrated: the estimate batches are left to the shards")

    def _cluster(self, dep: Deployment) -> list[Any]:
        """A shard's or an aggregator's subscribers, queryable and token (:mod:`.deployment`)."""
        import zenoh

        s, f, rt = self._session, self.fleet, self.runtime

        def put(key: str, body: bytes) -> None:
            s.put(key, body, congestion_control=zenoh.CongestionControl.BLOCK)

        def token(kind: str) -> Any:
            def on(sample: Any) -> None:
                sign = "+" if sample.kind == zenoh.SampleKind.PUT else "-"
                rt.submit(kind + sign, str(sample.key_expr), b"")

            return on

        dep.put = put
        dep.ask_calibration = self._ask_calibration
        out = [s.declare_subscriber(calibration_key(f), lambda x: self._submit("calibration", x))]
        role = dep.role
        if role.shard is not None:
            out.append(s.liveliness().declare_token(shard_token(role.shard, rt.instance)))
            return out
        assert dep.election is not None
        return out + [
            s.declare_subscriber(partials_key(f, "*"), lambda x: self._submit("partial", x)),
            s.declare_subscriber(windows_key(f), lambda x: self._submit("window", x)),
            s.declare_queryable(calibration_key(f), self._on_calibration_query),
            s.liveliness().declare_subscriber("fdi/shards/*/*", token("shard"), history=True),
            s.liveliness().declare_token(aggregator_token(dep.election.me)),
            s.liveliness().declare_subscriber(
                aggregator_token("*"), token("aggregator"), history=True
            ),
        ]

    def _on_calibration_query(self, query: Any) -> None:
        """The active aggregator answers ``fdi/{fleet}/calibration`` (Zenoh thread)."""
        import zenoh

        dep = self.runtime.deployment
        if dep is None or not dep.active:
            return
        for fleet, blob in list(dep.calibrations.items()):
            if zenoh.KeyExpr(calibration_key(fleet)).intersects(query.key_expr):
                query.reply(calibration_key(fleet), blob)

    def _ask_calibration(self, fleet: str) -> None:
        def ask() -> None:
            session = self._session
            if session is None:
                return
            try:
                for reply in session.get(calibration_key(fleet), timeout=5.0):
                    if reply.ok is not None:
                        self.runtime.submit("calibration", "", reply.ok.payload.to_bytes())
            except Exception as exc:  # a closed session or an unreachable peer: just log it
                log.info("calibration query of %s failed: %s", fleet, exc)

        threading.Thread(target=ask, daemon=True).start()

    def _submit(self, kind: str, sample: Any) -> None:
        self.runtime.submit(kind, str(sample.key_expr), sample.payload.to_bytes())

    def _on_health_query(self, query: Any) -> None:
        """Answer ``fdi/{fleet}/health/**`` from the published health (Zenoh thread)."""
        import zenoh

        for key, body in self.runtime.health_items():
            if zenoh.KeyExpr(key).intersects(query.key_expr):
                query.reply(key, body)

    def _on_ingest_query(self, query: Any) -> None:
        """Answer ``fdi/services/{instance}/ingest``: the queue's depth and capacity."""
        rt = self.runtime
        body = json.dumps({"queue_depth": rt.queue_depth, "queue_capacity": rt.queue_size})
        query.reply(ingest_key(rt.instance), body)

    def _ask_descriptor(self, selector: str) -> None:
        now = time.monotonic()
        if now - self._asked.get(selector, -1e9) < ASK_EVERY:
            return
        self._asked[selector] = now
        threading.Thread(target=self._query_descriptors, args=(selector,), daemon=True).start()

    def _query_descriptors(self, selector: str) -> None:
        session = self._session
        if session is None:
            return
        try:
            for reply in session.get(selector, timeout=2.0):
                if reply.ok is not None:
                    self.runtime.submit("descriptor", "", reply.ok.payload.to_bytes())
        except Exception as exc:  # a closed session or an unreachable peer: just log it
            log.info("descriptor query %s failed: %s", selector, exc)
