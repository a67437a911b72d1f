"""HTTP API (FastAPI). ``create_app`` is a factory: no app is built at import time.

Endpoints (all under ``/api/v1``; README "HTTP API" has examples):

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

import asyncio
import dataclasses
import secrets
import time
from collections.abc import AsyncIterator
from pathlib import Path as FilePath
from typing import Annotated, Any

from fastapi import Depends, FastAPI, Header, HTTPException, Path, Query, Request
from fastapi.responses import PlainTextResponse, Response, StreamingResponse
from fastapi.routing import APIRoute
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel

from . import __version__
from .bus import ServiceBus
from .core.surrogate import channel_indices
from .metrics import family, label
from .monitor import TRACK_EVERY, FleetMonitor, MonitorConfig
from .schema import (
    CalibrateAccepted,
    CalibrateRequest,
    CalibrationInfo,
    ConfigUpdate,
    ConfigView,
    Diagnosis,
    FilterHealth,
    FilterHistory,
    FilterStatus,
    FilterWindow,
    FleetInfo,
    Health,
    IngestInfo,
    ShipTrack,
    Tracks,
    Transition,
)
from .store import ReportStore

STATIC = FilePath(__file__).parent / "static"
#: seconds between keep-alive comments on an idle event stream
SSE_KEEPALIVE = 15.0


Creds = Annotated[HTTPAuthorizationCredentials | None, Depends(HTTPBearer(auto_error=False))]
FleetPath = Annotated[str, Path(description="Fleet id", pattern=r"^[A-Za-z0-9_\-]{1,64}$")]
#: largest integer a query may carry (SQLite's INTEGER is 64-bit; found by schemathesis)
MAX_INT = 2**62
#: filter ids: grids are at most 64 x 64
MAX_FILTER = 64 * 64 - 1
FilterPath = Annotated[
    int, Path(ge=0, le=MAX_FILTER, description="Filter id (row-major, cell (0,0) = 0)")
]


def _unprocessable(field: str, message: str) -> HTTPException:
    """A 422 in FastAPI's own validation-error shape, naming the field."""
    return HTTPException(
        422, [{"type": "value_error", "loc": ["body", field], "msg": message, "input": None}]
    )


def create_app(
    bus: ServiceBus,
    store: ReportStore,
    *,
    token: str | None = None,
    protect_reads: bool = False,
    lifespan: Any = None,
) -> FastAPI:
    """The service's FastAPI app over a running (or about to run) bus and a report store.

    Parameters
    ----------
    token : str, optional
        Bearer token of the mutating endpoints; None leaves them open (tests of the core only).
    protect_reads : bool
        Also require the token for reads (the dashboard's page itself stays readable; it asks
        for the token).
    """
    app = FastAPI(
        title="fleet-fdi",
        version=__version__,
        description="Fault detection and isolation for the distributed Kalman filters "
        "that track ships. Mutating endpoints need `Authorization: Bearer <token>`.",
        lifespan=lifespan,
    )
    started = time.monotonic()

    def check(creds: HTTPAuthorizationCredentials | None) -> None:
        if token is None:
            return
        if creds is None or not secrets.compare_digest(creds.credentials, token):
            raise HTTPException(
                401, "a valid bearer token is needed", headers={"WWW-Authenticate": "Bearer"}
            )

    # async: a sync dependency would cost every request a hop to the thread pool
    async def need_token(creds: Creds) -> None:
        check(creds)

    async def need_read(creds: Creds, request: Request) -> None:
        # EventSource cannot set headers: the token may come as ?token= on reads
        q = request.query_params.get("token")
        if q is not None:
            creds = HTTPAuthorizationCredentials(scheme="Bearer", credentials=q)
        check(creds)

    async def open_read() -> None:
        """Reads are open: no security scheme in the OpenAPI document either."""

    Write = Depends(need_token)
    Read = Depends(need_read if protect_reads else open_read)

    def fleet_monitor(fleet: str) -> FleetMonitor:
        fm = bus.monitor.fleets.get(fleet)
        if fm is None:
            raise HTTPException(404, f"unknown fleet {fleet!r}")
        return fm

    @app.get("/api/v1/health", response_model=Health, dependencies=[Read])
    def health() -> Health:
        return Health(
            version=__version__,
            instance=bus.instance,
            uptime_s=time.monotonic() - started,
            ingest=IngestInfo(
                **bus.counters.snapshot(),
                queue_depth=bus.queue_depth,
                queue_capacity=bus.queue_size,
                queue_bytes=bus.queued_bytes,
                queue_bytes_capacity=bus.queue_bytes,
                samples_per_s=bus.sample_rate.rate(),
                samples_total=bus.sample_rate.total,
            ),
            fleets=sorted(bus.monitor.fleets),
        )

    @app.get("/api/v1/fleets", response_model=list[FleetInfo], dependencies=[Read])
    def fleets() -> list[FleetInfo]:
        with bus.lock:
            return [
                FleetInfo(
                    fleet=f,
                    n_filters=fm.n_filters,
                    grid=next(iter(fm.descriptors.values())).grid,
                    cell_spread=fm.spread,
                    state=fm.phase,
                    samples_seen=fm.samples_seen,
                    windows=fm.windows_done,
                    restarts=fm.restarts,
                    last_step=fm.last_processed,
                )
                for f, fm in sorted(bus.monitor.fleets.items())
            ]

    @app.get(
        "/api/v1/fleets/{fleet}/filters", response_model=list[FilterHealth], dependencies=[Read]
    )
    async def filters(
        fleet: FleetPath,
        status: Annotated[
            FilterStatus | None, Query(description="Only filters with this status")
        ] = None,
    ) -> Response:
        # the JSON as last published (after every window and status change): the hot read
        # neither waits for a window's tests nor serialises anything
        body = bus.health_json(fleet, status)
        if body is None:
            raise HTTPException(404, f"unknown fleet {fleet!r}")
        return Response(body, media_type="application/json")

    def known_filter(fm: FleetMonitor, fleet: str, filter_id: int) -> None:
        if filter_id >= fm.n_filters:
            raise HTTPException(
                404, f"fleet {fleet!r} has filters 0..{fm.n_filters - 1}, not {filter_id}"
            )

    @app.get(
        "/api/v1/fleets/{fleet}/filters/{filter_id}",
        response_model=FilterHealth,
        dependencies=[Read],
    )
    def one_filter(fleet: FleetPath, filter_id: FilterPath) -> Response:
        body = bus.health_one(fleet, filter_id)  # as last published, like the list
        if body is None:
            with bus.lock:
                known_filter(fleet_monitor(fleet), fleet, filter_id)
            raise HTTPException(404, f"fleet {fleet!r} has not published its health yet")
        return Response(body, media_type="application/json")

    @app.get(
        "/api/v1/fleets/{fleet}/filters/{filter_id}/history",
        response_model=FilterHistory,
        dependencies=[Read],
    )
    def filter_history(
        fleet: FleetPath,
        filter_id: FilterPath,
        since: Annotated[float | None, Query(description="Windows ending after [s]")] = None,
        until: Annotated[float | None, Query(description="Windows ending at or before [s]")] = None,
        before: Annotated[
            int | None,
            Query(ge=0, le=MAX_INT, description="Windows with a smaller index (paging)"),
        ] = None,
        limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    ) -> FilterHistory:
        with bus.lock:
            fm = bus.monitor.fleets.get(fleet)
            if fm is not None:
                known_filter(fm, fleet, filter_id)
        if fm is None and fleet not in store.fleets():
            raise HTTPException(404, f"unknown fleet {fleet!r}")
        rows = store.reports(fleet, limit=limit + 1, since=since, until=until, before_index=before)
        items = [_filter_window(r, filter_id) for r in rows[:limit]]
        more = len(rows) > limit
        return FilterHistory(
            fleet=fleet,
            filter_id=filter_id,
            items=items,
            next_before=items[-1].window_index if more and items else None,
        )

    @app.get("/api/v1/fleets/{fleet}/tracks", response_model=Tracks, dependencies=[Read])
    def tracks(
        fleet: FleetPath,
        ship: Annotated[int | None, Query(ge=0, le=MAX_INT, description="Only this ship")] = None,
        since: Annotated[float | None, Query(description="Points after this time [s]")] = None,
    ) -> Tracks:
        with bus.lock:
            per = fleet_monitor(fleet).fused_tracks(ship)
        ships = []
        for sid, pts in per.items():
            rows = pts if since is None else pts[pts[:, 0] > since]
            ships.append(
                ShipTrack(ship_id=sid, points=[(r[0], r[1], r[2], r[3]) for r in rows.tolist()])
            )
        return Tracks(fleet=fleet, every_steps=TRACK_EVERY, ships=ships)

    @app.get(
        "/api/v1/fleets/{fleet}/diagnosis",
        response_model=Diagnosis,
        response_model_by_alias=True,
        dependencies=[Read],
    )
    def diagnosis(fleet: FleetPath) -> Diagnosis:
        with bus.lock:
            fm = fleet_monitor(fleet)
            if fm.latest is None:
                raise HTTPException(
                    404,
                    f"fleet {fleet!r} has no tested window yet (state: {fm.phase}, "
                    f"{fm.samples_seen} samples seen)",
                )
            return fm.latest

    @app.get(
        "/api/v1/fleets/{fleet}/calibration",
        response_model=CalibrationInfo,
        dependencies=[Read],
    )
    def calibration(fleet: FleetPath) -> CalibrationInfo:
        with bus.lock:
            fm = fleet_monitor(fleet)
            if fm.calibration is None:
                raise HTTPException(404, f"fleet {fleet!r} is still calibrating")
            return fm.calibration

    @app.post(
        "/api/v1/fleets/{fleet}/calibrate",
        response_model=CalibrateAccepted,
        status_code=202,
        dependencies=[Write],
    )
    def calibrate(fleet: FleetPath, body: CalibrateRequest | None = None) -> CalibrateAccepted:
        req = body or CalibrateRequest()
        fm = fleet_monitor(fleet)

        def apply() -> tuple[int, int]:
            try:
                period = fm.recalibrate(start_step=req.start_step, steps=req.steps)
            except ValueError as exc:
                raise _unprocessable("start_step", str(exc)) from None
            store.set_config(fleet, fm.cfg.as_dict())
            return period

        start, steps = bus.mutate(apply)
        return CalibrateAccepted(fleet=fleet, state=fm.phase, start_step=start, steps=steps)

    def config_view(fm: FleetMonitor, recalibrating: bool = False) -> ConfigView:
        return ConfigView(
            fleet=fm.fleet,
            config=fm.cfg.as_dict(),
            lag_policy="data" if fm.cfg.lag_depth is None else "fixed",
            recalibrating=recalibrating,
        )

    @app.get("/api/v1/fleets/{fleet}/config", response_model=ConfigView, dependencies=[Read])
    def get_config(fleet: FleetPath) -> ConfigView:
        with bus.lock:
            return config_view(fleet_monitor(fleet))

    @app.put("/api/v1/fleets/{fleet}/config", response_model=ConfigView, dependencies=[Write])
    def put_config(fleet: FleetPath, body: ConfigUpdate) -> ConfigView:
        fm = fleet_monitor(fleet)

        def apply() -> ConfigView:
            new = _updated(fm.cfg, body)
            recal = fm.reconfigure(new)
            store.set_config(fleet, new.as_dict())
            return config_view(fm, recal)

        return bus.mutate(apply)

    @app.get("/api/v1/fleets/{fleet}/reports", dependencies=[Read])
    def reports(
        fleet: FleetPath,
        limit: Annotated[int, Query(ge=1, le=10_000, description="Most reports returned")] = 100,
        since: Annotated[
            float | None, Query(description="Only windows ending after this time [s]")
        ] = None,
        until: Annotated[float | None, Query(description="Windows ending at or before [s]")] = None,
        before: Annotated[
            int | None,
            Query(ge=0, le=MAX_INT, description="Windows with a smaller index (paging)"),
        ] = None,
        alarm: Annotated[bool, Query(description="Only windows with an alarm")] = False,
    ) -> list[dict[str, Any]]:
        if fleet not in bus.monitor.fleets and fleet not in store.fleets():
            raise HTTPException(404, f"unknown fleet {fleet!r}")
        return store.reports(
            fleet, limit=limit, since=since, until=until, before_index=before, alarm_only=alarm
        )

    @app.get("/api/v1/fleets/{fleet}/alarms", response_model=list[Transition], dependencies=[Read])
    def alarms(
        fleet: FleetPath,
        limit: Annotated[int, Query(ge=1, le=10_000)] = 100,
        filter_id: Annotated[
            int | None, Query(ge=0, le=MAX_FILTER, description="Only this filter")
        ] = None,
    ) -> list[Transition]:
        """Status transitions (healthy -> faulty and back, calibration), newest first."""
        if fleet not in bus.monitor.fleets and fleet not in store.fleets():
            raise HTTPException(404, f"unknown fleet {fleet!r}")
        rows = store.transitions(fleet, limit=limit, filter_id=filter_id)
        return [Transition.model_validate(r) for r in rows]

    @app.get(
        "/api/v1/fleets/{fleet}/events",
        dependencies=[Read],
        response_class=StreamingResponse,
        responses={200: {"content": {"text/event-stream": {}}}},
    )
    async def events(
        fleet: FleetPath,
        request: Request,
        last_event_id: Annotated[int | None, Header(ge=0)] = None,
    ) -> StreamingResponse:
        """Server-sent events of the fleet: ``window`` (each report, compact), ``status``
        (StatusChange) and ``alarm`` (AlarmEvent); ``Last-Event-ID`` resumes a stream."""
        fleet_monitor(fleet)
        sub, backlog = bus.hub.subscribe(fleet, last_event_id)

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
                bus.hub.unsubscribe(sub)

        return StreamingResponse(
            stream(),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    @app.get("/metrics", response_class=PlainTextResponse, dependencies=[Read])
    def metrics() -> PlainTextResponse:
        return PlainTextResponse(
            _metrics_text(bus, time.monotonic() - started),
            media_type="text/plain; version=0.0.4",
        )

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


def _updated(cfg: MonitorConfig, body: ConfigUpdate) -> MonitorConfig:
    """``cfg`` with the options of ``body``; 422 naming the field when they do not fit."""
    ch: dict[str, Any] = {}
    for name in ("alpha", "window", "target", "fused_alarm", "fused_null", "fused_null_dof"):
        v = getattr(body, name)
        if v is not None:
            ch[name] = v
    for name in ("channels", "bank_channels"):
        v = getattr(body, name)
        if v is not None:
            ch[name] = tuple(dict.fromkeys(v))
            channel_indices(ch[name])
    if body.stride is not None:
        ch["stride"] = body.stride or None
    if body.lag_policy == "data":
        ch["lag_depth"] = None
    elif body.lag_depth is not None:
        ch["lag_depth"] = body.lag_depth
    stride = ch.get("stride", cfg.stride)
    window = ch.get("window", cfg.window)
    if stride is not None and window % stride:
        raise _unprocessable("stride", f"stride {stride} must divide window {window}")
    if stride is not None and stride > window:
        raise _unprocessable("stride", "stride must not exceed window")
    try:
        return dataclasses.replace(cfg, **ch)
    except ValueError as exc:  # MonitorConfig names the option first: "name: why" / "name must"
        field = str(exc).split(":")[0].split(" ")[0]
        raise _unprocessable(field, str(exc)) from None


def _filter_window(report: dict[str, Any], l: int) -> FilterWindow:
    def pick(key: str) -> dict[str, Any] | None:
        return next((r for r in report.get(key, []) if r.get("filter_id") == l), None)

    return FilterWindow(
        window_index=report["window_index"],
        window_start=report["window_start"],
        window_end=report["window_end"],
        status=report["status"].get(str(l), "healthy"),
        bank=pick("bank"),
        bank_global=pick("bank_global"),
        sensitivity=pick("sensitivity"),
        minmax=pick("minmax"),
        physical=[p for p in report.get("physical", []) if p.get("filter_id") == l],
        consistency=pick("consistency"),
    )


def _metrics_text(bus: ServiceBus, uptime: float) -> str:
    snap = bus.counters.snapshot()
    lines: list[str] = []
    lines += family(
        "fdi_uptime_seconds", "gauge", "Seconds since start.", [f"fdi_uptime_seconds {uptime:.3f}"]
    )
    lines += family(
        "fdi_ingest_messages_total",
        "counter",
        "Zenoh messages received and processed.",
        [
            f"fdi_ingest_messages_total{{{label(stage='received')}}} {snap['received']}",
            f"fdi_ingest_messages_total{{{label(stage='processed')}}} {snap['processed']}",
        ],
    )
    lines += family(
        "fdi_ingest_dropped_total",
        "counter",
        "Messages dropped, by reason.",
        [
            f"fdi_ingest_dropped_total{{{label(reason=r)}}} {n}"
            for r, n in sorted(snap["dropped"].items())
        ],
    )
    lines += family(
        "fdi_ingest_samples_per_second",
        "gauge",
        "(filter, ship) samples ingested per second over the last 10 s.",
        [f"fdi_ingest_samples_per_second {bus.sample_rate.rate():.3f}"],
    )
    lines += family(
        "fdi_ingest_samples_total",
        "counter",
        "(filter, ship) samples ingested since start.",
        [f"fdi_ingest_samples_total {bus.sample_rate.total}"],
    )
    lines += family(
        "fdi_ingest_queue_depth",
        "gauge",
        "Messages waiting.",
        [f"fdi_ingest_queue_depth {bus.queue_depth}"],
    )
    lines += family(
        "fdi_ingest_queue_capacity",
        "gauge",
        "Capacity of the ingest queue.",
        [f"fdi_ingest_queue_capacity {bus.queue_size}"],
    )
    lines += family(
        "fdi_ingest_queue_bytes",
        "gauge",
        "Payload bytes waiting in the ingest queue.",
        [f"fdi_ingest_queue_bytes {bus.queued_bytes}"],
    )
    lines += family(
        "fdi_ingest_queue_bytes_capacity",
        "gauge",
        "Byte bound of the ingest queue.",
        [f"fdi_ingest_queue_bytes_capacity {bus.queue_bytes}"],
    )
    lines += family(
        "fdi_batch_seconds",
        "histogram",
        "Handling time of one estimate batch; phase=window when it closed a test window.",
        bus.step_seconds.lines("fdi_batch_seconds", label(phase="step"))
        + bus.window_seconds.lines("fdi_batch_seconds", label(phase="window")),
    )
    with bus.lock:
        fleets = sorted(bus.monitor.fleets.items())
        status = [(f, l, s) for f, fm in fleets for l, s in sorted(fm.status.items())]
    lines += family(
        "fdi_windows_total",
        "counter",
        "Test windows run since start.",
        [f"fdi_windows_total{{{label(fleet=f)}}} {bus.windows_total.get(f, 0)}" for f, _ in fleets],
    )
    lines += family(
        "fdi_alarms_total",
        "counter",
        "Filters turned faulty since start.",
        [f"fdi_alarms_total{{{label(fleet=f)}}} {bus.alarms_total.get(f, 0)}" for f, _ in fleets],
    )
    lines += family(
        "fdi_filter_status",
        "gauge",
        "1 for the status each filter is in.",
        [
            f"fdi_filter_status{{{label(fleet=f, filter=l, status=st)}}} {int(s == st)}"
            for f, l, s in status
            for st in ("calibrating", "healthy", "faulty")
        ],
    )
    lines += family(
        "fdi_sse_clients",
        "gauge",
        "Open event streams.",
        [f"fdi_sse_clients {bus.hub.n_subscribers}"],
    )
    return "\n".join(lines) + "\n"
