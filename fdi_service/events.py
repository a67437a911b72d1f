"""Service events for server-sent events: a thread-safe hub between the ingest worker and the
HTTP server's event loop.

The worker publishes (``publish`` from any thread); each SSE client owns a bounded asyncio
queue fed through ``loop.call_soon_threadsafe``. A slow client loses its oldest events (counted
in ``dropped``), never blocks the worker. The last ``keep`` events are kept so that a client
reconnecting with ``Last-Event-ID`` gets what it missed.
"""

from __future__ import annotations

import asyncio
import json
import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Event:
    """One event: its sequence number (the SSE id), kind (the SSE event name) and JSON data."""

    seq: int
    kind: str
    fleet: str
    data: str

    def encode(self) -> bytes:
        """The event in the text/event-stream format."""
        return f"id: {self.seq}\nevent: {self.kind}\ndata: {self.data}\n\n".encode()


@dataclass(eq=False)
class Subscription:
    """One client's queue, on the event loop that serves it."""

    loop: asyncio.AbstractEventLoop
    fleet: str | None
    queue: asyncio.Queue[Event] = field(default_factory=lambda: asyncio.Queue(maxsize=1000))
    dropped: int = 0

    def _put(self, ev: Event) -> None:  # runs on the subscription's loop
        if self.queue.full():
            self.queue.get_nowait()
            self.dropped += 1
        self.queue.put_nowait(ev)


class EventHub:
    """Fan-out of service events to SSE subscribers.

    Parameters
    ----------
    keep : int
        Events kept for clients that reconnect with ``Last-Event-ID``.
    """

    def __init__(self, keep: int = 1000) -> None:
        self._lock = threading.Lock()
        self._seq = 0
        self._ring: deque[Event] = deque(maxlen=keep)
        self._subs: set[Subscription] = set()
        self.published = 0

    def publish(self, kind: str, fleet: str, data: Any) -> Event:
        """Send ``data`` (a pydantic model, or anything JSON can encode) to the subscribers."""
        body = data.model_dump_json(by_alias=True) if hasattr(data, "model_dump_json") else None
        text = body if body is not None else json.dumps(data)
        with self._lock:
            self._seq += 1
            ev = Event(self._seq, kind, fleet, text)
            self._ring.append(ev)
            subs = [s for s in self._subs if s.fleet in (None, fleet)]
            self.published += 1
        for s in subs:
            try:
                s.loop.call_soon_threadsafe(s._put, ev)
            except RuntimeError:  # the client's loop closed: it is going away
                self.unsubscribe(s)
        return ev

    def subscribe(
        self, fleet: str | None, last_id: int | None = None
    ) -> tuple[Subscription, list[Event]]:
        """A new subscription on the running loop, and the kept events after ``last_id``."""
        sub = Subscription(asyncio.get_running_loop(), fleet)
        with self._lock:
            self._subs.add(sub)
            backlog = (
                []
                if last_id is None
                else [e for e in self._ring if e.seq > last_id and fleet in (None, e.fleet)]
            )
        return sub, backlog

    def unsubscribe(self, sub: Subscription) -> None:
        with self._lock:
            self._subs.discard(sub)

    @property
    def n_subscribers(self) -> int:
        with self._lock:
            return len(self._subs)

    @property
    def dropped(self) -> int:
        with self._lock:
            return sum(s.dropped for s in self._subs)
