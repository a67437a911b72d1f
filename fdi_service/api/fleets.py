"""Fleet resources: ``/fleets``, and per fleet its tracks, latest diagnosis and calibration
(``GET .../calibration``, ``POST .../calibrate``)."""

from __future__ import annotations

from typing import Annotated

import numpy as np
from fastapi import APIRouter, HTTPException, Query

from ..models.geo import to_lat_lon
from ..monitor import TRACK_EVERY
from ..schema import (
    CalibrateAccepted,
    CalibrateRequest,
    CalibrationInfo,
    Diagnosis,
    FleetInfo,
    Grid,
    ShipTrack,
    Tracks,
)
from .deps import MAX_INT, Auth, FleetPath, Runtime, unprocessable, view_of

__all__ = ["router"]


def _cells(grid: Grid) -> list[list[tuple[float, float]]] | None:
    """The cells' corners in latitude and longitude [deg], by filter id (row-major from the
    south-west cell), or None without a geodetic reference."""
    if grid.geodetic is None:
        return None
    r, c = np.divmod(np.arange(grid.rows * grid.cols), grid.cols)
    x0 = grid.origin[0] + c * grid.cell_size
    y0 = grid.origin[1] + r * grid.cell_size
    xs = np.stack([x0, x0 + grid.cell_size, x0 + grid.cell_size, x0], axis=1)
    ys = np.stack([y0, y0, y0 + grid.cell_size, y0 + grid.cell_size], axis=1)
    lat, lon = to_lat_lon(grid.geodetic, xs, ys)
    return [list(zip(a.tolist(), b.tolist(), strict=True)) for a, b in zip(lat, lon, strict=True)]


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
        view = rt.view(fleet)
        if per is None or view is None:
            raise HTTPException(404, f"unknown fleet {fleet!r}")
        grid = view.info.grid
        ships = []
        for sid, pts in per.items():
            rows = pts if since is None else pts[pts[:, 0] > since]
            ll = None
            if grid.geodetic is not None and rows.size:
                lat, lon = to_lat_lon(grid.geodetic, rows[:, 1], rows[:, 2])
                ll = list(zip(lat.tolist(), lon.tolist(), strict=True))
            ships.append(
                ShipTrack(
                    ship_id=sid,
                    points=[(p[0], p[1], p[2], p[3]) for p in rows.tolist()],
                    lat_lon=ll,
                )
            )
        return Tracks(fleet=fleet, every_steps=TRACK_EVERY, ships=ships, cells=_cells(grid))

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
        if v.calibration is None and v.info.calibration_error is not None:
            raise HTTPException(
                404,
                f"fleet {fleet!r}: calibration failed ({v.info.calibration_failures} times): "
                f"{v.info.calibration_error}; a new reference period is under way",
            )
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
