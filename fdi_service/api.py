"""HTTP API (FastAPI). ``create_app`` is a factory: no app is built at import time.

Endpoints (all under ``/api/v1``):

- ``GET /health`` -- service status, ingest counters (received, processed, dropped by reason),
  queue depth, uptime.
- ``GET /fleets`` -- fleets known to the service and their state.
- ``GET /fleets/{fleet}/filters`` and ``/filters/{filter_id}`` -- status and latest statistics.
- ``GET /fleets/{fleet}/diagnosis`` -- the latest window's report.
- ``GET /fleets/{fleet}/calibration`` -- reference period, p, chosen lag depth.
- ``GET /fleets/{fleet}/reports?limit=&since=`` -- window history from SQLite.
"""

from __future__ import annotations

import time
from typing import Annotated, Any

from fastapi import FastAPI, HTTPException, Path, Query
from pydantic import BaseModel, Field

from . import __version__
from .bus import ServiceBus
from .monitor import FleetMonitor
from .schema import CalibrationInfo, Diagnosis, FilterStatus, FilterTestResult
from .store import ReportStore


class IngestInfo(BaseModel):
    received: int
    processed: int
    dropped: dict[str, int] = Field(description="Dropped messages by reason")
    dropped_total: int
    queue_depth: int


class Health(BaseModel):
    status: str = "ok"
    version: str
    uptime_s: float = Field(description="Seconds since the service started [s]")
    ingest: IngestInfo
    fleets: list[str]


class FleetInfo(BaseModel):
    fleet: str
    n_filters: int
    state: str = Field(description="calibrating | monitoring")
    samples_seen: int
    windows: int
    restarts: int = Field(description="Times the source's step count restarted")


class FilterHealth(BaseModel):
    filter_id: int
    status: FilterStatus
    cell_centre: tuple[float, float]
    window_index: int | None = Field(None, description="Window of the latest statistics")
    window_end: float | None = None
    bank: FilterTestResult | None = None
    bank_global: FilterTestResult | None = None
    sensitivity: FilterTestResult | None = None
    minmax: FilterTestResult | None = None


FleetPath = Annotated[str, Path(description="Fleet id", pattern=r"^[A-Za-z0-9_\-]{1,64}$")]
FilterPath = Annotated[int, Path(ge=0, description="Filter id (row-major, cell (0,0) = 0)")]


def _pick(results: list[FilterTestResult], l: int) -> FilterTestResult | None:
    return next((r for r in results if r.filter_id == l), None)


def create_app(bus: ServiceBus, store: ReportStore, *, lifespan: Any = None) -> FastAPI:
    """The service's FastAPI app over a running (or about to run) bus and a report store."""
    app = FastAPI(
        title="fleet-fdi",
        version=__version__,
        description="Fault detection and isolation for the distributed Kalman filters "
        "that track ships.",
        lifespan=lifespan,
    )
    started = time.monotonic()

    def fleet_monitor(fleet: str) -> FleetMonitor:
        fm = bus.monitor.fleets.get(fleet)
        if fm is None:
            raise HTTPException(404, f"unknown fleet {fleet!r}")
        return fm

    @app.get("/api/v1/health", response_model=Health)
    def health() -> Health:
        return Health(
            version=__version__,
            uptime_s=time.monotonic() - started,
            ingest=IngestInfo(**bus.counters.snapshot(), queue_depth=bus.queue_depth),
            fleets=sorted(bus.monitor.fleets),
        )

    @app.get("/api/v1/fleets", response_model=list[FleetInfo])
    def fleets() -> list[FleetInfo]:
        with bus.lock:
            return [
                FleetInfo(
                    fleet=f,
                    n_filters=fm.n_filters,
                    state=fm.state,
                    samples_seen=fm.samples_seen,
                    windows=fm.windows_done,
                    restarts=fm.restarts,
                )
                for f, fm in sorted(bus.monitor.fleets.items())
            ]

    def filter_health(fm: FleetMonitor, l: int) -> FilterHealth:
        d = fm.latest
        return FilterHealth(
            filter_id=l,
            status=fm.status[l],
            cell_centre=(float(fm.centres[l, 0]), float(fm.centres[l, 1])),
            window_index=None if d is None else d.window_index,
            window_end=None if d is None else d.window_end,
            bank=None if d is None else _pick(d.bank, l),
            bank_global=None if d is None else _pick(d.bank_global, l),
            sensitivity=None if d is None else _pick(d.sensitivity, l),
            minmax=None if d is None else _pick(d.minmax, l),
        )

    @app.get("/api/v1/fleets/{fleet}/filters", response_model=list[FilterHealth])
    def filters(fleet: FleetPath) -> list[FilterHealth]:
        with bus.lock:
            fm = fleet_monitor(fleet)
            return [filter_health(fm, l) for l in range(fm.n_filters)]

    @app.get("/api/v1/fleets/{fleet}/filters/{filter_id}", response_model=FilterHealth)
    def one_filter(fleet: FleetPath, filter_id: FilterPath) -> FilterHealth:
        with bus.lock:
            fm = fleet_monitor(fleet)
            if filter_id >= fm.n_filters:
                raise HTTPException(
                    404, f"fleet {fleet!r} has filters 0..{fm.n_filters - 1}, not {filter_id}"
                )
            return filter_health(fm, filter_id)

    @app.get(
        "/api/v1/fleets/{fleet}/diagnosis",
        response_model=Diagnosis,
        response_model_by_alias=True,
    )
    def diagnosis(fleet: FleetPath) -> Diagnosis:
        with bus.lock:
            fm = fleet_monitor(fleet)
            if fm.latest is None:
                raise HTTPException(
                    404,
                    f"fleet {fleet!r} has no tested window yet (state: {fm.state}, "
                    f"{fm.samples_seen} samples seen)",
                )
            return fm.latest

    @app.get("/api/v1/fleets/{fleet}/calibration", response_model=CalibrationInfo)
    def calibration(fleet: FleetPath) -> CalibrationInfo:
        with bus.lock:
            fm = fleet_monitor(fleet)
            if fm.calibration is None:
                raise HTTPException(404, f"fleet {fleet!r} is still calibrating")
            return fm.calibration

    @app.get("/api/v1/fleets/{fleet}/reports")
    def reports(
        fleet: FleetPath,
        limit: Annotated[int, Query(ge=1, le=10_000, description="Most reports returned")] = 100,
        since: Annotated[
            float | None, Query(description="Only windows ending after this time [s]")
        ] = None,
    ) -> list[dict[str, Any]]:
        if fleet not in bus.monitor.fleets and fleet not in store.fleets():
            raise HTTPException(404, f"unknown fleet {fleet!r}")
        return store.reports(fleet, limit=limit, since=since)

    return app
