"""Zenoh side of the service: subscribe and hand the raw messages to the runtime; publish what
it gives out; answer health queries; announce the service.

In: ``fleet/{fleet}/filters/*/estimates`` and ``.../descriptor`` (and the descriptors' queryable,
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

from .runtime import ServiceRuntime
from .schema import ingest_key, liveliness_key

__all__ = ["ZenohBus"]

log = logging.getLogger(__name__)
#: least time between two queries for the same descriptor [s]
ASK_EVERY = 5.0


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
        self._asked: dict[str, float] = {}

    def start(self) -> None:
        """Open the session, start the runtime's worker, ask for the fleet's descriptors."""
        import zenoh

        self._session = zenoh.open(self.conf)
        f, rt = self.fleet, self.runtime
        self._entities = [
            self._session.declare_subscriber(
                f"fleet/{f}/filters/*/estimates", lambda s: self._submit("estimates", s)
            ),
            self._session.declare_subscriber(
                f"fleet/{f}/filters/*/descriptor", lambda s: self._submit("descriptor", s)
            ),
            self._session.declare_queryable(f"fdi/{f}/health/**", self._on_health_query),
            self._session.declare_queryable(ingest_key(rt.instance), self._on_ingest_query),
            self._session.liveliness().declare_token(liveliness_key(rt.instance)),
        ]
        rt.outbox = self._session
        rt.request_descriptor = self._ask_descriptor
        rt.start()
        self._query_descriptors(f"fleet/{f}/filters/*/descriptor")

    def stop(self) -> None:
        """Stop the runtime's worker, then close the session."""
        self.runtime.stop()
        self.runtime.outbox = None
        for e in self._entities:
            e.undeclare()
        self._entities = []
        if self._session is not None:
            self._session.close()
            self._session = None

    def __enter__(self) -> ZenohBus:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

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
