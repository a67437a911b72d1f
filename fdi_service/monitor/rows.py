"""One processed step -> the rows each test family needs.

:func:`step_rows` reads the track rings once per step: the samples that count (tracks past
their warm-up with a full history), their outputs, innovations and inputs, and the bank's
body-frame regressors of each filter. The fused family builds its TS-ARMAX rows from the same
arrays (:meth:`fdi_service.monitor.families.fused.FusedFamily.rows`); the physical family's
rows come from the twins (:meth:`~fdi_service.monitor.families.physical.PhysicalFamily.step`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from ..core.body_frame import body_regressors
from .tracks import TrackRings

__all__ = [
    "STACK_DENSITY",
    "TRACK_STRIDE",
    "BankRows",
    "BankStack",
    "PhysicalRows",
    "StepRows",
    "step_rows",
]

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
#: track id of (filter l, ship slot s) in the bank's rows: l * TRACK_STRIDE + s
TRACK_STRIDE = 10_000_019
#: the share of a step's (filter, ship) pairs with a sample above which the families sum the
#: filters as one stack (StepRows.dense); below it a stack would mostly add zeros (a ship of
#: an 8 x 8 grid is in 9 of the 64 filters' cells), and they go filter by filter
STACK_DENSITY = 0.5
#: one filter's bank rows of a step: regressors (n, C, 20), base (n, C), target (n, C), track
BankRows = tuple[Array, Array, Array, IntArray]
#: one filter's physical rows of a step: scores H (n, P), sum G^T S^-1 G (P, P), ship slots
PhysicalRows = tuple[Array, Array, IntArray]


@dataclass(frozen=True)
class BankStack:
    """Every filter's bank rows of a step over the step's m ships, whether they count or
    not (:attr:`StepRows.valid`): regressors (L, m, C, 28), base (L, m, C), target (L, m, C),
    track ids (L, m). The bank sums the filters of one model shape as one stack
    (:meth:`fdi_service.monitor.families.bank.BankFamily.accumulate`)."""

    phi: Array
    base: Array
    target: Array
    track: IntArray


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
    bank_stack: BankStack | None = None
    phys: dict[int, PhysicalRows] = field(default_factory=dict)

    @functools.cached_property
    def dense(self) -> bool:
        """Whether most (filter, ship) pairs of the step have a sample (STACK_DENSITY)."""
        return bool(self.valid.mean() >= STACK_DENSITY) if self.valid.size else False

    @functools.cached_property
    def bank(self) -> dict[int, BankRows]:
        """Each filter's bank rows of the samples that count (from :attr:`bank_stack`)."""
        st, out = self.bank_stack, dict[int, BankRows]()
        if st is None:
            return out
        for l in range(self.valid.shape[0]):
            sel = np.nonzero(self.valid[l])[0]
            if sel.size:
                out[l] = (st.phi[l, sel], st.base[l, sel], st.target[l, sel], st.track[l, sel])
        return out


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
    if list(bank_channels) != list(range(phi_b.shape[2])):
        phi_b, base_b, tgt_b = (a[:, :, bank_channels] for a in (phi_b, base_b, tgt_b))
    stack = BankStack(phi_b, base_b, tgt_b, track)
    return StepRows(k, t, ships, v, hy, he, hu, z[:, ships], rings.hm[:, ships], stack, phys)
