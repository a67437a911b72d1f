"""A Stone Soup constant-velocity tracker per (cell, ship) on recorded AIS traffic, monitored
by fleet-fdi through the Reporter SDK: no input, no heading, reports at irregular times.

    pip install -e '.[examples]'                     # Stone Soup
    fdi-service --fleet solent &                     # the monitor
    python -m clients.examples.stonesoup_cv --fleet solent [FILE]

Each track is a Stone Soup ``GaussianState`` (state x, vx, y, vy) moved by a
``KalmanPredictor`` on ``CombinedLinearGaussianTransitionModel([ConstantVelocity(q)] * 2)``
and corrected by a ``KalmanUpdater`` on a ``LinearGaussian`` position measurement: the
surveillance community's framework, with the model the descriptor declares (kind ``cv``,
``accel_psd`` = q). A cycle with a report updates, then predicts to the next cycle; one
without predicts only. The replay (:mod:`vessel_sim.replay`) supplies reports, grid and
descriptors; :mod:`clients.examples.replay_driver` the loop and the publishing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import numpy.typing as npt

from vessel_sim.replay import Replay

from . import replay_driver

Array = npt.NDArray[np.float64]
SPEED_SD = 8.0  # prior sd of a new track's velocity [m/s], as the replay's built-in tracker
EPOCH = datetime(2000, 1, 1, tzinfo=UTC)


class StoneSoupCV:
    """One cell's Stone Soup tracks (:class:`clients.examples.replay_driver.Tracker`)."""

    def __init__(self, ts: float, accel_psd: float, r: Array) -> None:
        from stonesoup.models.measurement.linear import LinearGaussian
        from stonesoup.models.transition.linear import (
            CombinedLinearGaussianTransitionModel,
            ConstantVelocity,
        )
        from stonesoup.predictor.kalman import KalmanPredictor
        from stonesoup.updater.kalman import KalmanUpdater

        self.ts, self.r = ts, r
        model = CombinedLinearGaussianTransitionModel(
            [ConstantVelocity(accel_psd), ConstantVelocity(accel_psd)]
        )
        self.measurement = LinearGaussian(ndim_state=4, mapping=(0, 2), noise_covar=r)
        self.predictor = KalmanPredictor(model)
        self.updater = KalmanUpdater(self.measurement)
        self.tracks: dict[int, Any] = {}  # ship -> (prediction for this cycle, its cycle)
        self.cycles: dict[int, int] = {}

    def _time(self, cycle: int) -> datetime:
        return EPOCH + timedelta(seconds=cycle * self.ts)

    def start(self, ship: int, z: Array, speed: float, course: float) -> None:
        from stonesoup.types.state import GaussianState

        x = np.array([[z[0]], [speed * math.cos(course)], [z[1]], [speed * math.sin(course)]])
        p = np.diag([self.r[0, 0], SPEED_SD**2, self.r[1, 1], SPEED_SD**2])
        p[0, 2] = p[2, 0] = self.r[0, 1]
        self.cycles[ship] = 0
        prior = GaussianState(x, p, timestamp=self._time(0))
        self.cycles[ship] = 1
        self.tracks[ship] = self.predictor.predict(prior, timestamp=self._time(1))

    def cycle(self, ship: int, z: Array | None) -> tuple[Array, Array, Array]:
        from stonesoup.types.detection import Detection
        from stonesoup.types.hypothesis import SingleHypothesis

        pred = self.tracks[ship]
        mp = self.updater.predict_measurement(pred, self.measurement)
        y = np.asarray(mp.state_vector, float).ravel()
        s = np.asarray(mp.covar, float)
        e = np.zeros(2)
        state = pred
        if z is not None:
            det = Detection(z.reshape(2, 1), timestamp=pred.timestamp)
            state = self.updater.update(SingleHypothesis(pred, det))
            e = z - y
        self.cycles[ship] += 1
        self.tracks[ship] = self.predictor.predict(state, timestamp=self._time(self.cycles[ship]))
        return y, e, s

    def stop(self, ship: int) -> None:
        self.tracks.pop(ship, None)


def trackers(replay: Replay) -> list[StoneSoupCV]:
    """One Stone Soup cell per grid cell, with the descriptors' cycle, q and R."""
    d = replay.descriptors()[0]
    return [
        StoneSoupCV(d.ts, d.parameters["accel_psd"], np.asarray(d.measurement_noise))
        for _ in range(replay.n_filters)
    ]


def main(argv: Sequence[str] | None = None) -> int:
    return replay_driver.main(argv, __doc__ or "", trackers)


if __name__ == "__main__":
    raise SystemExit(main())
