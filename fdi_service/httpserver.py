"""The HTTP server's limits: how many connections it holds, and how long a client may take
to send a request's headers.

uvicorn bounds the requests it runs (``limit_concurrency`` answers 503 beyond it) and the
idle time of a kept-alive connection, but not a connection that sends half a request and
waits: 1,100 of those under ``ulimit -n 1024`` held 996 sockets after 39 s and the API
stopped answering, with nothing logged. :class:`HttpLimits` adds both bounds to uvicorn's
own protocol (httptools where installed, else h11):

- ``max_connections``: a connection beyond it is closed as soon as it is accepted (its
  descriptor freed at once), and the first such is logged, then every 100th; the bound is
  lowered to the process's descriptor limit less a reserve (SQLite, Zenoh, the log), and
  said so, where that is smaller;
- ``header_timeout``: a connection whose request headers are not complete this long after
  its first byte (or after it opened) is closed, and counted the same way.

Nothing here is numerical; the API's routes know nothing of it.
"""

from __future__ import annotations

import asyncio
import logging
import resource
from dataclasses import dataclass, field
from typing import Any

from fastapi import FastAPI

__all__ = ["FD_RESERVE", "HttpLimits", "serve"]

log = logging.getLogger(__name__)
#: descriptors kept for everything but HTTP connections (SQLite, Zenoh, logs, pipes)
FD_RESERVE = 64


@dataclass
class HttpLimits:
    """The server's bounds (module docstring); ``refused`` and ``timed_out`` count the
    connections closed by each."""

    max_connections: int = 256
    header_timeout: float = 10.0
    keep_alive: float = 5.0
    refused: int = field(default=0, init=False)
    timed_out: int = field(default=0, init=False)

    def effective_connections(self) -> int:
        """``max_connections``, lowered to the descriptor limit less FD_RESERVE."""
        soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
        if soft == resource.RLIM_INFINITY:
            return self.max_connections
        return max(1, min(self.max_connections, int(soft) - FD_RESERVE))

    def protocol(self) -> type[asyncio.Protocol]:
        """uvicorn's HTTP protocol class with these limits."""
        base: type[Any]
        try:
            from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

            base = HttpToolsProtocol
        except ImportError:  # uvicorn without httptools
            from uvicorn.protocols.http.h11_impl import H11Protocol

            base = H11Protocol
        limits = self
        cap = self.effective_connections()

        class Guarded(base):  # type: ignore[misc]
            _header_timer: asyncio.TimerHandle | None = None
            _armed_for: object = None

            def connection_made(self, transport: Any) -> None:
                super().connection_made(transport)
                if len(self.connections) > cap:
                    limits.refused += 1
                    if limits.refused % 100 == 1:
                        log.warning(
                            "HTTP: %d connections open, at the bound (--http-max-connections "
                            "%d): closing new ones (%d so far)",
                            len(self.connections) - 1,
                            cap,
                            limits.refused,
                        )
                    transport.close()
                    return
                self._arm()

            def data_received(self, data: bytes) -> None:
                cycle = getattr(self, "cycle", None)
                idle = cycle is None or cycle.response_complete
                if idle and self._header_timer is None:
                    self._arm()
                super().data_received(data)
                if self._header_timer is not None and getattr(self, "cycle", None) is not (
                    self._armed_for
                ):
                    self._disarm()  # a new request's headers are complete

            def connection_lost(self, exc: Exception | None) -> None:
                self._disarm()
                super().connection_lost(exc)

            def _arm(self) -> None:
                self._armed_for = getattr(self, "cycle", None)
                self._header_timer = self.loop.call_later(limits.header_timeout, self._expire)

            def _disarm(self) -> None:
                if self._header_timer is not None:
                    self._header_timer.cancel()
                    self._header_timer = None

            def _expire(self) -> None:
                self._header_timer = None
                if getattr(self, "cycle", None) is self._armed_for:
                    limits.timed_out += 1
                    if limits.timed_out % 100 == 1:
                        log.warning(
                            "HTTP: a request's headers took more than %g s "
                            "(--http-header-timeout): connection closed (%d so far)",
                            limits.header_timeout,
                            limits.timed_out,
                        )
                    self.transport.close()

        return Guarded


def serve(app: FastAPI, host: str, port: int, limits: HttpLimits) -> None:
    """Run ``app`` under uvicorn with ``limits`` until the process is told to stop."""
    import uvicorn

    cap = limits.effective_connections()
    if cap < limits.max_connections:
        log.warning(
            "HTTP: --http-max-connections %d lowered to %d: the process may open %d "
            "descriptors (ulimit -n), %d are kept for the rest",
            limits.max_connections,
            cap,
            cap + FD_RESERVE,
            FD_RESERVE,
        )
    uvicorn.run(
        app,
        host=host,
        port=port,
        http=limits.protocol(),
        limit_concurrency=cap + 1,  # uvicorn answers 503 from len(connections) >= it
        timeout_keep_alive=max(1, round(limits.keep_alive)),
        log_level="warning",
        timeout_graceful_shutdown=3,  # open event streams never end by themselves
    )
