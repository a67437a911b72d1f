"""The sea area cut into an R x C grid of cells, one local filter per cell (Fig. 10.52).

Filter ids are row-major from 0: cell (row 0, col 0), the south-west one, is filter 0;
rows run south to north (y), columns west to east (x).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Grid:
    """Grid geometry: ``rows`` x ``cols`` square cells of side ``cell_size`` [m].

    ``margin`` [m] widens each cell into its filter's coverage, so neighbouring filters
    overlap and every ship is seen by several filters (the fuzzy weights need that).
    ``spread`` is the membership spread v [m] (Eq. 10.165).
    """

    rows: int = 2
    cols: int = 2
    cell_size: float = 1000.0
    origin: tuple[float, float] = (-1000.0, -1000.0)
    margin: float = 1000.0
    spread: float = 750.0

    @property
    def n_cells(self) -> int:
        return self.rows * self.cols

    @property
    def centre(self) -> tuple[float, float]:
        return (
            self.origin[0] + 0.5 * self.cols * self.cell_size,
            self.origin[1] + 0.5 * self.rows * self.cell_size,
        )

    def cell_centres(self) -> Array:
        """(L, 2) centres [m], row-major."""
        r, c = np.divmod(np.arange(self.n_cells), self.cols)
        return np.stack(
            [
                self.origin[0] + (c + 0.5) * self.cell_size,
                self.origin[1] + (r + 0.5) * self.cell_size,
            ],
            axis=1,
        )

    def coverage_bounds(self) -> Array:
        """(L, 4): x_min, x_max, y_min, y_max of each filter's coverage [m]."""
        c = self.cell_centres()
        h = 0.5 * self.cell_size + self.margin
        return np.stack([c[:, 0] - h, c[:, 0] + h, c[:, 1] - h, c[:, 1] + h], axis=1)

    def covers(self, pos: Array) -> npt.NDArray[np.bool_]:
        """(L, n) which filters cover each of the positions (n, 2) [m]."""
        b = self.coverage_bounds()
        x, y = pos[None, :, 0], pos[None, :, 1]
        return (x >= b[:, 0:1]) & (x <= b[:, 1:2]) & (y >= b[:, 2:3]) & (y <= b[:, 3:4])
