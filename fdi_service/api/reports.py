"""Stored history: every window's report (``/reports``) and the status transitions
(``/alarms``), from SQLite."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Response

from ..schema import Transition
from .deps import MAX_FILTER, MAX_INT, Auth, FleetPath, Runtime, Store

__all__ = ["router"]


def router(auth: Auth) -> APIRouter:
    r = APIRouter(prefix="/api/v1/fleets/{fleet}", dependencies=[auth.read])

    @r.get("/reports")
    def reports(
        rt: Runtime,
        store: Store,
        fleet: FleetPath,
        response: Response,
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
        """Every window's report, newest first. Windows the database has not taken yet (it
        refuses writes: /health ``store``) are returned from memory and listed in the
        ``X-FDI-Unstored`` header."""
        if not rt.knows(fleet):
            raise HTTPException(404, f"unknown fleet {fleet!r}")
        unstored = store.status()["unstored"].get(fleet)
        if unstored:
            response.headers["X-FDI-Unstored"] = ",".join(map(str, unstored))
        return store.reports(
            fleet, limit=limit, since=since, until=until, before_index=before, alarm_only=alarm
        )

    @r.get("/alarms", response_model=list[Transition])
    def alarms(
        rt: Runtime,
        store: Store,
        fleet: FleetPath,
        limit: Annotated[int, Query(ge=1, le=10_000)] = 100,
        filter_id: Annotated[
            int | None, Query(ge=0, le=MAX_FILTER, description="Only this filter")
        ] = None,
    ) -> list[Transition]:
        """Status transitions (healthy -> faulty and back, calibration), newest first."""
        if not rt.knows(fleet):
            raise HTTPException(404, f"unknown fleet {fleet!r}")
        rows = store.transitions(fleet, limit=limit, filter_id=filter_id)
        return [Transition.model_validate(row) for row in rows]

    return r
