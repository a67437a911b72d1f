"""``GET /fleets/{fleet}/events``: server-sent events (``window``, ``status``, ``alarm``,
``notice``)."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Header, Request
from fastapi.responses import StreamingResponse

from .deps import Auth, FleetPath, Runtime, view_of

__all__ = ["SSE_KEEPALIVE", "router"]

#: seconds between keep-alive comments on an idle event stream
SSE_KEEPALIVE = 15.0


def router(auth: Auth) -> APIRouter:
    r = APIRouter(dependencies=[auth.read])

    @r.get(
        "/api/v1/fleets/{fleet}/events",
        response_class=StreamingResponse,
        responses={200: {"content": {"text/event-stream": {}}}},
    )
    async def events(
        rt: Runtime,
        fleet: FleetPath,
        request: Request,
        last_event_id: Annotated[int | None, Header(ge=0)] = None,
    ) -> StreamingResponse:
        """Server-sent events of the fleet: ``window`` (each report, compact), ``status``
        (StatusChange), ``alarm`` (AlarmEvent) and ``notice`` (FleetNotice: a changed
        descriptor, a second source); ``Last-Event-ID`` resumes a stream."""
        view_of(rt, fleet)
        sub, backlog = rt.hub.subscribe(fleet, last_event_id)

        async def stream() -> AsyncIterator[bytes]:
            try:
                yield b"retry: 2000\n\n"
                for ev in backlog:
                    yield ev.encode()
                while not await request.is_disconnected():
                    try:
                        ev = await asyncio.wait_for(sub.queue.get(), SSE_KEEPALIVE)
                    except TimeoutError:
                        yield b": keep-alive\n\n"
                        continue
                    yield ev.encode()
            finally:
                rt.hub.unsubscribe(sub)

        return StreamingResponse(
            stream(),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    return r
