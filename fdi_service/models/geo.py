"""Plane coordinates of a grid <-> latitude and longitude (WGS 84), through pyproj.

A :class:`~fdi_service.schema.Geodetic` reference names the projection's origin and kind;
plane x [m] points east and y [m] north of it. ``aeqd`` (azimuthal equidistant) keeps
distances from the origin exact: over a harbour or a coastline of some 50 km its scale error
is below 1e-5, far under any sensor's noise.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import numpy.typing as npt
from pyproj import Transformer

from ..schema import Geodetic

__all__ = ["to_plane", "to_lat_lon"]

Array = npt.NDArray[np.float64]


@lru_cache(maxsize=32)
def _transformers(g: Geodetic) -> tuple[Transformer, Transformer]:
    crs = (
        f"+proj={g.projection} +lat_0={g.origin_lat} +lon_0={g.origin_lon} "
        "+datum=WGS84 +units=m +no_defs"
    )
    fwd = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
    inv = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    return fwd, inv


def to_plane(g: Geodetic, lat: npt.ArrayLike, lon: npt.ArrayLike) -> tuple[Array, Array]:
    """East x [m] and north y [m] of latitudes and longitudes [deg]."""
    x, y = _transformers(g)[0].transform(np.asarray(lon, float), np.asarray(lat, float))
    return np.asarray(x, float), np.asarray(y, float)


def to_lat_lon(g: Geodetic, x: npt.ArrayLike, y: npt.ArrayLike) -> tuple[Array, Array]:
    """Latitude and longitude [deg] of plane coordinates x, y [m]."""
    lon, lat = _transformers(g)[1].transform(np.asarray(x, float), np.asarray(y, float))
    return np.asarray(lat, float), np.asarray(lon, float)
