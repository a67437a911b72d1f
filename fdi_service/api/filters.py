"""Filter resources: health (as last published), one filter, its history per window."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Response

from ..schema import FilterHealth, FilterHistory, FilterStatus, FilterWindow
from .deps import MAX_INT, Auth, FilterPath, FleetPath, Runtime, Store, known_filter, view_of

__all__ = ["filter_window", "router"]


def router(auth: Auth) -> APIRouter:
    r = APIRouter(prefix="/api/v1/fleets/{fleet}/filters", dependencies=[auth.read])

    @r.get("", response_model=list[FilterHealth])
    async def filters(
        rt: Runtime,
        fleet: FleetPath,
        status: Annotated[
            FilterStatus | None, Query(description="Only filters with this status")
        ] = None,
    ) -> Response:
        # the JSON as last published (after every window and status change): the hot read
        # neither waits for a window's tests nor serialises anything
        body = rt.health_json(fleet, status)
        if body is None:
            raise HTTPException(404, f"unknown fleet {fleet!r}")
        return Response(body, media_type="application/json")

    @r.get("/{filter_id}", response_model=FilterHealth)
    def one_filter(rt: Runtime, fleet: FleetPath, filter_id: FilterPath) -> Response:
        body = rt.health_one(fleet, filter_id)  # as last published, like the list
        if body is None:
            known_filter(view_of(rt, fleet), filter_id)
            raise HTTPException(404, f"fleet {fleet!r} has not published its health yet")
        return Response(body, media_type="application/json")

    @r.get("/{filter_id}/history", response_model=FilterHistory)
    def filter_history(
        rt: Runtime,
        store: Store,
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
        v = rt.view(fleet)
        if v is not None:
            known_filter(v, filter_id)
        elif fleet not in store.fleets():
            raise HTTPException(404, f"unknown fleet {fleet!r}")
        rows = store.reports(fleet, limit=limit + 1, since=since, until=until, before_index=before)
        items = [filter_window(row, filter_id) for row in rows[:limit]]
        more = len(rows) > limit
        return FilterHistory(
            fleet=fleet,
            filter_id=filter_id,
            items=items,
            next_before=items[-1].window_index if more and items else None,
        )

    return r


def filter_window(report: dict[str, Any], l: int) -> FilterWindow:
    """Filter l's tests in one stored report."""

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
        tuning=pick("tuning"),
        sensor=pick("sensor"),
        consistency=pick("consistency"),
    )
