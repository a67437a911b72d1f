"""HTTP API (FastAPI). ``create_app`` is a factory: no app is built at import time.

One router per resource (:mod:`.health`, :mod:`.fleets`, :mod:`.filters`, :mod:`.config`,
:mod:`.reports`, :mod:`.events`); their dependencies are the ``Annotated`` aliases of
:mod:`.deps`; the routes read the runtime's read model, never the monitor.

Endpoints (all under ``/api/v1``; docs/api.md has examples):

- ``GET /health`` -- service status, ingest counters (received, processed, dropped by reason),
  queue depth, ingest rate, uptime.
- ``GET /fleets`` -- fleets known to the service, their grid and state.
- ``GET /fleets/{fleet}/filters[?status=]`` and ``/filters/{filter_id}`` -- health and the
  latest statistics; ``/filters/{filter_id}/history`` -- its statistics per window (time
  range, pages).
- ``GET /fleets/{fleet}/tracks`` -- recent fused track of every ship.
- ``GET /fleets/{fleet}/diagnosis`` -- the latest window's report.
- ``GET /fleets/{fleet}/calibration``, ``POST /fleets/{fleet}/calibrate`` -- calibration info;
  recalibrate on a coming reference period.
- ``GET`` / ``PUT /fleets/{fleet}/config`` -- the method options in force (alpha, N, target,
  lag policy, ...).
- ``GET /fleets/{fleet}/reports`` and ``/alarms`` -- window history, status transitions.
- ``GET /fleets/{fleet}/events`` -- server-sent events: ``window``, ``status``, ``alarm``.

Outside ``/api/v1``: ``GET /metrics`` (Prometheus text format) and the dashboard at ``/``.

Security: mutating endpoints need ``Authorization: Bearer <token>``; with
``protect_reads`` every endpoint but the dashboard's static files does.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel

from .. import __version__
from ..runtime import ServiceRuntime
from ..store import ReportStore
from . import config, events, filters, fleets, health, reports
from .deps import auth

__all__ = ["create_app"]

STATIC = Path(__file__).parent.parent / "static"


def create_app(
    runtime: ServiceRuntime,
    store: ReportStore,
    *,
    token: str | None = None,
    protect_reads: bool = False,
    read_token: str | None = None,
    lifespan: Any = None,
) -> FastAPI:
    """The service's FastAPI app over a (running or about to run) runtime and a report store.

    Parameters
    ----------
    token : str, optional
        Bearer token of the mutating endpoints; None leaves them open (tests of the core only).
    protect_reads : bool
        Also require the token for reads (the dashboard's page itself stays readable; it asks
        for the token).
    read_token : str, optional
        A second token that reads accept (with ``protect_reads``), writes not: for
        dashboards and monitoring that must not change the service.
    """
    app = FastAPI(
        title="fleet-fdi",
        version=__version__,
        description="Fault detection and isolation for the distributed Kalman filters "
        "that track ships. Mutating endpoints need `Authorization: Bearer <token>`.",
        lifespan=lifespan,
    )
    app.state.runtime, app.state.store, app.state.started = runtime, store, time.monotonic()
    a = auth(token, protect_reads, read_token)
    for resource in (health, fleets, filters, config, reports, events):
        app.include_router(resource.router(a))
    _document_errors(app, protect_reads=protect_reads and token is not None)
    if STATIC.is_dir():
        app.mount("/", StaticFiles(directory=STATIC, html=True), name="dashboard")
    return app


class ErrorBody(BaseModel):
    """An error answer: ``detail`` says what was wrong (a list naming fields on 422)."""

    detail: Any


def _document_errors(app: FastAPI, *, protect_reads: bool) -> None:
    """The 404s and 401s the routes answer, in the OpenAPI document."""
    for r in app.routes:
        if not isinstance(r, APIRoute):
            continue
        if "{fleet}" in r.path:
            r.responses.setdefault(
                404,
                {"model": ErrorBody, "description": "Unknown fleet or filter, or none yet"},
            )
        if (r.methods or set()) & {"PUT", "POST"} or protect_reads:
            r.responses.setdefault(
                401, {"model": ErrorBody, "description": "A valid bearer token is needed"}
            )
        if (r.methods or set()) & {"PUT", "POST"}:
            r.responses.setdefault(400, {"model": ErrorBody, "description": "The body is not JSON"})
