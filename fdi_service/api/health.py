"""``GET /api/v1/health`` (service status, ingest counters) and ``GET /metrics`` (Prometheus)."""

from __future__ import annotations

import time

from fastapi import APIRouter, Request
from fastapi.responses import PlainTextResponse

from .. import __version__
from ..metrics import family, label
from ..runtime import ServiceRuntime
from ..schema import DeploymentInfo, Health, IngestInfo, StoreInfo
from .deps import Auth, Runtime

__all__ = ["metrics_text", "router"]


def router(auth: Auth) -> APIRouter:
    r = APIRouter(dependencies=[auth.read])

    @r.get("/api/v1/health", response_model=Health)
    def health(rt: Runtime, request: Request) -> Health:
        problems = rt.problems()
        return Health(
            status="degraded" if problems else "ok",
            problems=problems,
            version=__version__,
            instance=rt.instance,
            uptime_s=time.monotonic() - request.app.state.started,
            ingest=IngestInfo(
                **rt.counters.snapshot(),
                queue_depth=rt.queue_depth,
                queue_capacity=rt.queue_size,
                queue_bytes=rt.queued_bytes,
                queue_bytes_capacity=rt.queue_bytes,
                samples_per_s=rt.sample_rate.rate(),
                samples_total=rt.sample_rate.total,
            ),
            store=StoreInfo(**rt.store.status()),
            fleets=rt.fleet_names(),
            deployment=None
            if rt.deployment is None
            else DeploymentInfo(
                **rt.deployment.describe(),
                left_to_shards=rt.left_to_shards,
                receives_estimates=rt.receives_estimates,
            ),
        )

    @r.get("/metrics", response_class=PlainTextResponse)
    def metrics(rt: Runtime, request: Request) -> PlainTextResponse:
        return PlainTextResponse(
            metrics_text(rt, time.monotonic() - request.app.state.started),
            media_type="text/plain; version=0.0.4",
        )

    return r


def metrics_text(rt: ServiceRuntime, uptime: float) -> str:
    """The Prometheus text exposition of the runtime's counters and the filters' status."""
    return "\n".join(_ingest_metrics(rt, uptime) + _fleet_metrics(rt)) + "\n"


def _ingest_metrics(rt: ServiceRuntime, uptime: float) -> list[str]:
    """Uptime, ingest counters, queue and batch timing."""
    snap = rt.counters.snapshot()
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
        "fdi_ingest_estimate_bytes_total",
        "counter",
        "Payload bytes of the estimate batches received.",
        [f"fdi_ingest_estimate_bytes_total {snap['estimate_bytes']}"],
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
        [f"fdi_ingest_samples_per_second {rt.sample_rate.rate():.3f}"],
    )
    lines += family(
        "fdi_ingest_samples_total",
        "counter",
        "(filter, ship) samples ingested since start.",
        [f"fdi_ingest_samples_total {rt.sample_rate.total}"],
    )
    lines += family(
        "fdi_ingest_queue_depth",
        "gauge",
        "Messages waiting.",
        [f"fdi_ingest_queue_depth {rt.queue_depth}"],
    )
    lines += family(
        "fdi_ingest_queue_capacity",
        "gauge",
        "Capacity of the ingest queue.",
        [f"fdi_ingest_queue_capacity {rt.queue_size}"],
    )
    lines += family(
        "fdi_ingest_queue_bytes",
        "gauge",
        "Payload bytes waiting in the ingest queue.",
        [f"fdi_ingest_queue_bytes {rt.queued_bytes}"],
    )
    lines += family(
        "fdi_ingest_queue_bytes_capacity",
        "gauge",
        "Byte bound of the ingest queue.",
        [f"fdi_ingest_queue_bytes_capacity {rt.queue_bytes}"],
    )
    st = rt.store.status()
    lines += family(
        "fdi_store_errors_total",
        "counter",
        "Writes to the database that failed (retries included).",
        [f"fdi_store_errors_total {st['errors']}"],
    )
    lines += family(
        "fdi_store_queue",
        "gauge",
        "Writes waiting in memory for the database.",
        [f"fdi_store_queue {st['queued']}"],
    )
    lines += family(
        "fdi_store_lost_total",
        "counter",
        "Queued reports dropped beyond the store queue's bound.",
        [f"fdi_store_lost_total {st['lost']}"],
    )
    lines += family(
        "fdi_batch_seconds",
        "histogram",
        "Handling time of one estimate batch; phase=window when it closed a test window.",
        rt.step_seconds.lines("fdi_batch_seconds", label(phase="step"))
        + rt.window_seconds.lines("fdi_batch_seconds", label(phase="window")),
    )
    return lines


def _fleet_metrics(rt: ServiceRuntime) -> list[str]:
    """Windows, alarms and status per fleet and filter; open event streams."""
    lines: list[str] = []
    views = rt.views()
    fleets = [v.info.fleet for v in views]
    status = [(v.info.fleet, l, s) for v in views for l, s in sorted(v.status.items())]
    lines += family(
        "fdi_windows_total",
        "counter",
        "Test windows run since start.",
        [f"fdi_windows_total{{{label(fleet=f)}}} {rt.windows_total.get(f, 0)}" for f in fleets],
    )
    lines += family(
        "fdi_alarms_total",
        "counter",
        "Filters turned faulty since start.",
        [f"fdi_alarms_total{{{label(fleet=f)}}} {rt.alarms_total.get(f, 0)}" for f in fleets],
    )
    lines += family(
        "fdi_filter_status",
        "gauge",
        "1 for the status each filter is in.",
        [
            f"fdi_filter_status{{{label(fleet=f, filter=l, status=st)}}} {int(s == st)}"
            for f, l, s in status
            for st in ("calibrating", "healthy", "faulty", "unmonitored")
        ],
    )
    lines += family(
        "fdi_sse_clients",
        "gauge",
        "Open event streams.",
        [f"fdi_sse_clients {rt.hub.n_subscribers}"],
    )
    return lines
