"""The reference period's rows, kept until the calibration (then dropped).

The monitor keeps no raw samples after the reference: :class:`ReferenceBuffer` holds the rows
each family calibrates from, for a fixed subset of the ships' whole tracks when the fleet is
larger than ``reference_samples`` allows (:func:`kept_ships`).
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["ReferenceBuffer", "RowStore", "kept_ships"]

IntArray = npt.NDArray[np.int64]


def kept_ships(ship_ids: IntArray, fraction: float) -> npt.NDArray[np.bool_]:
    """Which ships a reference keeping ``fraction`` of the fleet keeps: a fixed subset,
    by a multiplicative hash of the ship id (the same ships at every step: whole tracks)."""
    if fraction >= 1.0:
        return np.ones(ship_ids.shape, bool)
    h = (ship_ids.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(11)
    return np.asarray(h.astype(np.float64) * 2.0**-53 < fraction)


class RowStore:
    """Reference rows of one model (lists of arrays, concatenated at calibration)."""

    def __init__(self) -> None:
        self.parts: dict[str, list[npt.NDArray[Any]]] = defaultdict(list)

    def add(self, **arrays: npt.NDArray[Any]) -> None:
        for k, v in arrays.items():
            self.parts[k].append(v)

    def get(self, key: str) -> npt.NDArray[Any]:
        return np.concatenate(self.parts[key], axis=0)

    @property
    def n(self) -> int:
        return int(sum(a.shape[0] for a in self.parts.get("track", [])))


class ReferenceBuffer:
    """The reference period of one fleet: its first and last step, the share of ships it
    keeps, and the rows of each family (fused, and per filter bank, physical, tuning and
    sensor)."""

    def __init__(self, n_filters: int) -> None:
        self.n_filters = n_filters
        self.first: int | None = None
        self.steps: tuple[int, int] = (0, 0)
        self.clear()

    def clear(self) -> None:
        """Empty the stores of rows (the period's first step is kept)."""
        self.keep_share = 1.0  # fraction of the ships whose tracks the reference keeps
        self.seen = 0  # fused samples of the reference period, kept or not
        self.fused = RowStore()
        self.bank = {l: RowStore() for l in range(self.n_filters)}
        self.phys = {l: RowStore() for l in range(self.n_filters)}
        self.tuning = {l: RowStore() for l in range(self.n_filters)}
        self.sensor = {l: RowStore() for l in range(self.n_filters)}

    def start(self, k: int, n_ships: int, steps: int, max_samples: int) -> None:
        """The period starts at step k with ``n_ships`` ships per step over ``steps`` steps."""
        self.first = k
        self.keep_share = min(1.0, max_samples / max(n_ships * steps, 1))

    @property
    def n_steps(self) -> int:
        """Steps of the completed period."""
        return self.steps[1] - self.steps[0] + 1
