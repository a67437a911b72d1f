"""The API's dependencies, as ``Annotated`` aliases: the runtime, the report store, the path
parameters, and the bearer-token checks of reads and writes."""

from __future__ import annotations

import secrets
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from ..runtime import FleetView, ServiceRuntime
from ..store import ReportStore

__all__ = [
    "MAX_FILTER",
    "MAX_INT",
    "Auth",
    "FilterPath",
    "FleetPath",
    "Runtime",
    "Store",
    "auth",
    "known_filter",
    "unprocessable",
    "view_of",
]

#: largest integer a query may carry (SQLite's INTEGER is 64-bit; found by schemathesis)
MAX_INT = 2**62
#: filter ids: grids are at most 64 x 64
MAX_FILTER = 64 * 64 - 1


def _runtime(request: Request) -> ServiceRuntime:
    rt: ServiceRuntime = request.app.state.runtime
    return rt


def _store(request: Request) -> ReportStore:
    st: ReportStore = request.app.state.store
    return st


Runtime = Annotated[ServiceRuntime, Depends(_runtime)]
Store = Annotated[ReportStore, Depends(_store)]
FleetPath = Annotated[str, Path(description="Fleet id", pattern=r"^[A-Za-z0-9_\-]{1,64}$")]
FilterPath = Annotated[
    int, Path(ge=0, le=MAX_FILTER, description="Filter id (row-major, cell (0,0) = 0)")
]
Creds = Annotated[HTTPAuthorizationCredentials | None, Depends(HTTPBearer(auto_error=False))]


class Auth:
    """The read and write dependencies of one app (``Depends`` objects for the routes)."""

    def __init__(self, read: Any, write: Any) -> None:
        self.read = read
        self.write = write


def auth(token: str | None, protect_reads: bool, read_token: str | None = None) -> Auth:
    """Writes need ``Authorization: Bearer <token>``; reads too with ``protect_reads``
    (``?token=`` also works on reads: EventSource cannot set headers), or ``read_token``,
    which reads accept and writes do not. ``token`` None leaves everything open (tests of
    the core only)."""

    def check(creds: HTTPAuthorizationCredentials | None, accepted: tuple[str, ...]) -> None:
        if token is None:
            return
        given = "" if creds is None else creds.credentials
        # every accepted token compared, in constant time each
        ok = [secrets.compare_digest(given, t) for t in accepted]
        if creds is None or not any(ok):
            raise HTTPException(
                401, "a valid bearer token is needed", headers={"WWW-Authenticate": "Bearer"}
            )

    writers = (token,) if token is not None else ()
    readers = writers + ((read_token,) if read_token is not None else ())

    # async: a sync dependency would cost every request a hop to the thread pool
    async def need_token(creds: Creds) -> None:
        check(creds, writers)

    async def need_read(creds: Creds, request: Request) -> None:
        q = request.query_params.get("token")
        if q is not None:
            creds = HTTPAuthorizationCredentials(scheme="Bearer", credentials=q)
        check(creds, readers)

    async def open_read() -> None:
        """Reads are open: no security scheme in the OpenAPI document either."""

    return Auth(Depends(need_read if protect_reads else open_read), Depends(need_token))


def view_of(rt: ServiceRuntime, fleet: str) -> FleetView:
    """The fleet's view; 404 if it is not monitored."""
    v = rt.view(fleet)
    if v is None:
        raise HTTPException(404, f"unknown fleet {fleet!r}")
    return v


def known_filter(v: FleetView, filter_id: int) -> None:
    """404 unless the fleet has filter ``filter_id``."""
    n = v.info.n_filters
    if filter_id >= n:
        raise HTTPException(404, f"fleet {v.info.fleet!r} has filters 0..{n - 1}, not {filter_id}")


def unprocessable(field: str, message: str) -> HTTPException:
    """A 422 in FastAPI's own validation-error shape, naming the field."""
    return HTTPException(
        422, [{"type": "value_error", "loc": ["body", field], "msg": message, "input": None}]
    )
