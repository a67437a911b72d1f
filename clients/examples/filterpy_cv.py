"""A FilterPy constant-velocity tracker per (cell, ship) on recorded AIS traffic, monitored by
fleet-fdi through the Reporter SDK: no input, no heading, reports at irregular times.

    pip install -e '.[examples]'                     # FilterPy
    fdi-service --fleet solent &                     # the monitor
    python -m clients.examples.filterpy_cv --fleet solent [FILE]

Each track is a ``filterpy.kalman.KalmanFilter`` (state x, vx, y, vy) with the continuous
white-noise acceleration model (``Q_continuous_white_noise``, intensity q [m^2/s^3]) at the
replay's cycle: what the descriptor says (kind ``cv``, ``accel_psd`` = q). A cycle with a
report runs ``update`` then ``predict``; one without runs ``predict`` only. The replay
(:mod:`vessel_sim.replay`) supplies the reports, the grid and the descriptors;
:mod:`clients.examples.replay_driver` the cycle loop and the publishing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from vessel_sim.replay import Replay

from . import replay_driver

Array = npt.NDArray[np.float64]
SPEED_SD = 8.0  # prior sd of a new track's velocity [m/s], as the replay's built-in tracker


class FilterPyCV:
    """One cell's FilterPy trackers (:class:`clients.examples.replay_driver.Tracker`)."""

    def __init__(self, ts: float, accel_psd: float, r: Array) -> None:
        from filterpy.common import Q_continuous_white_noise

        self.ts, self.r = ts, r
        self.f = np.array([[1, ts, 0, 0], [0, 1, 0, 0], [0, 0, 1, ts], [0, 0, 0, 1.0]])
        self.q = Q_continuous_white_noise(dim=2, dt=ts, spectral_density=accel_psd, block_size=2)
        self.h = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
        self.tracks: dict[int, Any] = {}

    def start(self, ship: int, z: Array, speed: float, course: float) -> None:
        from filterpy.kalman import KalmanFilter

        kf = KalmanFilter(dim_x=4, dim_z=2)
        kf.F, kf.Q, kf.H, kf.R = self.f, self.q, self.h, self.r
        kf.x = np.array([z[0], speed * math.cos(course), z[1], speed * math.sin(course)])
        kf.P = np.diag([self.r[0, 0], SPEED_SD**2, self.r[1, 1], SPEED_SD**2])
        kf.P[0, 2] = kf.P[2, 0] = self.r[0, 1]
        kf.predict()
        self.tracks[ship] = kf

    def cycle(self, ship: int, z: Array | None) -> tuple[Array, Array, Array]:
        kf = self.tracks[ship]
        y = self.h @ kf.x
        s = self.h @ kf.P @ self.h.T + self.r
        e = np.zeros(2)
        if z is not None:
            kf.update(z)
            e = np.asarray(kf.y, float)
        kf.predict()
        return y, e, s

    def stop(self, ship: int) -> None:
        self.tracks.pop(ship, None)


def trackers(replay: Replay) -> list[FilterPyCV]:
    """One FilterPy cell per grid cell, with the descriptors' cycle, q and R."""
    d = replay.descriptors()[0]
    return [
        FilterPyCV(d.ts, d.parameters["accel_psd"], np.asarray(d.measurement_noise))
        for _ in range(replay.n_filters)
    ]


def main(argv: Sequence[str] | None = None) -> int:
    return replay_driver.main(argv, __doc__ or "", trackers)


if __name__ == "__main__":
    raise SystemExit(main())
