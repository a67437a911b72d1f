"""Local filters. The grid's filter banks share one interface, :class:`LocalFilterBank`."""

from __future__ import annotations

from typing import Protocol

import numpy as np
import numpy.typing as npt

from fdi_service.models.kalman import FilterOutput
from fdi_service.models.ship import ShipParameters


class LocalFilterBank(Protocol):
    """L local filters over n ships, stepped together (GridKalmanFilters, GridParticleFilters).

    ``step`` takes every filter's measurements z (L, n, 3), the earth-frame inputs u (n, 3)
    and the coverage (L, n), and returns what each filter publishes for the ships it tracked
    (:class:`FilterOutput`: predicted pose, innovation and its covariance, track ages) -- the
    fields of an EstimateBatch, whatever the filter.
    """

    n_filters: int
    n_ships: int

    def set_parameters(self, l: int, params: ShipParameters) -> None: ...

    def step(
        self,
        z: npt.NDArray[np.float64],
        u: npt.NDArray[np.float64],
        coverage: npt.NDArray[np.bool_],
    ) -> FilterOutput: ...
