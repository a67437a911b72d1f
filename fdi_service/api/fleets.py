"""Fleet resources: ``/fleets``, and per fleet its tracks, latest diagnosis and calibration
(``GET .../calibration``, ``POST .../calibrate``)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query

from ..monitor import TRACK_EVERY
from ..schema import (
    CalibrateAccepted,
    CalibrateRequest,
    CalibrationInfo,
    Diagnosis,
    FleetInfo,
    ShipTrack,
    Tracks,
)
from .deps import MAX_INT, Auth, FleetPath, Runtime, unprocessable, view_of

__all__ = ["router"]


def router(auth: Auth) -> APIRouter:
    r = APIRouter(prefix="/api/v1/fleets")

    @r.get("", response_model=list[FleetInfo], dependencies=[auth.read])
    def fleets(rt: Runtime) -> list[FleetInfo]:
        return [v.info for v in rt.views()]

    @r.get("/{fleet}/tracks", response_model=Tracks, dependencies=[auth.read])
    def tracks(
        rt: Runtime,
        fleet: FleetPath,
        ship: Annotated[int | None, Query(ge=0, le=MAX_INT, description="Only this ship")] = None,
        since: Annotated[float | None, Query(description="Points after this time [s]")] = None,
    ) -> Tracks:
        per = rt.tracks(fleet, ship)
        if per is None:
            raise HTTPException(404, f"unknown fleet {fleet!r}")
        ships = []
        for sid, pts in per.items():
            rows = pts if since is None else pts[pts[:, 0] > since]
            ships.append(
                ShipTrack(ship_id=sid, points=[(p[0], p[1], p[2], p[3]) for p in rows.tolist()])
            )
        return Tracks(fleet=fleet, every_steps=TRACK_EVERY, ships=ships)

    @r.get(
        "/{fleet}/diagnosis",
        response_model=Diagnosis,
        response_model_by_alias=True,
        dependencies=[auth.read],
    )
    def diagnosis(rt: Runtime, fleet: FleetPath) -> Diagnosis:
        v = view_of(rt, fleet)
        if v.latest is None:
            raise HTTPException(
                404,
                f"fleet {fleet!r} has no tested window yet (state: {v.phase}, "
                f"{v.samples_seen} samples seen)",
            )
        return v.latest

    @r.get("/{fleet}/calibration", response_model=CalibrationInfo, dependencies=[auth.read])
    def calibration(rt: Runtime, fleet: FleetPath) -> CalibrationInfo:
        v = view_of(rt, fleet)
        if v.calibration is None:
            raise HTTPException(404, f"fleet {fleet!r} is still calibrating")
        return v.calibration

    @r.post(
        "/{fleet}/calibrate",
        response_model=CalibrateAccepted,
        status_code=202,
        dependencies=[auth.write],
    )
    def calibrate(
        rt: Runtime, fleet: FleetPath, body: CalibrateRequest | None = None
    ) -> CalibrateAccepted:
        req = body or CalibrateRequest()
        view_of(rt, fleet)
        try:
            start, steps, phase = rt.recalibrate(fleet, req.start_step, req.steps)
        except KeyError:
            raise HTTPException(404, f"unknown fleet {fleet!r}") from None
        except ValueError as exc:
            raise unprocessable("start_step", str(exc)) from None
        return CalibrateAccepted(fleet=fleet, state=phase, start_step=start, steps=steps)

    return r
