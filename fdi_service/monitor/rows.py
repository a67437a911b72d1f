"""One processed step -> the rows each test family needs.

:func:`step_rows` reads the track rings once per step: the samples that count (tracks past
their warm-up with a full history), their outputs, innovations and inputs, and the bank's
body-frame regressors of each filter. The fused family builds its TS-ARMAX rows from the same
arrays (:meth:`fdi_service.monitor.families.fused.FusedFamily.rows`); the physical family's
rows come from the twins (:meth:`~fdi_service.monitor.families.physical.PhysicalFamily.step`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from ..core.body_frame import body_regressors
from .tracks import TrackRings

__all__ = ["TRACK_STRIDE", "BankRows", "PhysicalRows", "StepRows", "step_rows"]

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
#: track id of (filter l, ship slot s) in the bank's rows: l * TRACK_STRIDE + s
TRACK_STRIDE = 10_000_019
#: one filter's bank rows of a step: regressors (n, C, 20), base (n, C), target (n, C), track
BankRows = tuple[Array, Array, Array, IntArray]
#: one filter's physical rows of a step: scores H (n, P), sum G^T S^-1 G (P, P), ship slots
PhysicalRows = tuple[Array, Array, IntArray]


@dataclass
class StepRows:
    """The samples of step ``k`` at time ``t`` [s] that count, over the L filters.

    ``ships`` (m,) are the ship slots with a sample in some filter, ``valid`` (L, m) which
    filter has one; ``hy``, ``he``, ``hu`` (L, m, HISTORY + 1, 3) the ring histories of
    outputs, innovations and inputs, ``hm`` (L, m, HISTORY + 1) which of those steps had a
    report, ``z`` (L, m, 3) the measurements.
    """

    k: int
    t: float
    ships: npt.NDArray[np.intp]
    valid: npt.NDArray[np.bool_]
    hy: Array
    he: Array
    hu: Array
    z: Array
    hm: npt.NDArray[np.bool_]
    bank: dict[int, BankRows] = field(default_factory=dict)
    phys: dict[int, PhysicalRows] = field(default_factory=dict)


def step_rows(
    k: int,
    t: float,
    rings: TrackRings,
    valid: npt.NDArray[np.bool_],
    z: Array,
    *,
    bank_channels: list[int],
    own_output: bool,
    phys: dict[int, PhysicalRows],
) -> StepRows:
    """The rows of step k (module docstring).

    Parameters
    ----------
    valid : (L, ns) bool
        Which (filter, ship slot) samples count.
    z : (L, ns, 3) array
        The step's measurements [m, m, rad].
    bank_channels : list of int
        The bank's output channels.
    own_output : bool
        The bank's target: the filter's own next output (True) or measurement.
    phys : dict
        The physical family's rows of this step, per filter.
    """
    ships = np.nonzero(valid.any(axis=0))[0]
    v = valid[:, ships]  # (L, m)
    hy, he, hu = rings.hy[:, ships], rings.he[:, ships], rings.hu[:, ships]
    phi_b, tgt_b = body_regressors(hy, he, hu, None if own_output else z[:, ships])
    base_b = np.zeros_like(tgt_b)
    n_filters = valid.shape[0]
    track = (np.arange(n_filters)[:, None] * TRACK_STRIDE + ships[None, :]).astype(np.int64)
    bank: dict[int, BankRows] = {}
    for l in range(n_filters):
        sel = np.nonzero(v[l])[0]
        if sel.size:
            bank[l] = (
                phi_b[l, sel][:, bank_channels],
                base_b[l, sel][:, bank_channels],
                tgt_b[l, sel][:, bank_channels],
                track[l, sel],
            )
    return StepRows(k, t, ships, v, hy, he, hu, z[:, ships], rings.hm[:, ships], bank, phys)
