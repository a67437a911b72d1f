"""A filter's declared outputs and inputs -> the monitor's three output and input slots.

The monitor keeps every filter's outputs in three slots: x [m], y [m] and a heading-like
angle [rad] (the heading psi or the course over ground, whichever the filter measures), and
its inputs in three slots. A filter that declares fewer fills the rest with zeros (an
innovation of 0 with unit variance, an input of 0): the regressors built on them are zero on
the reference, so the calibration drops them (:func:`fdi_service.core.surrogate.identifiable`)
and the tests run on what the filter has. A version-1 filter (x, y, psi; three inputs) passes
through unchanged.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from ..schema import EstimateArrays, FilterDescriptor

__all__ = ["SLOT_OF", "SlotArrays", "present_slots", "to_slots"]

Array = npt.NDArray[np.float64]
#: the slot of each output name
SLOT_OF = {"x": 0, "y": 1, "psi": 2, "course": 2}
#: y_pred, innovation, innovation_cov, u in slots: (n, 3), (n, 3), (n, 3, 3), (n, 3)
SlotArrays = tuple[Array, Array, Array, Array]


def present_slots(d: FilterDescriptor) -> list[int]:
    """The output slots filter ``d`` measures."""
    return sorted(SLOT_OF[c] for c in d.output_channels)


def to_slots(b: EstimateArrays, d: FilterDescriptor) -> SlotArrays:
    """Batch ``b`` of filter ``d`` in the monitor's slots (module docstring)."""
    c, q = b.n_outputs, b.n_inputs
    if c == 3 and q == 3:
        return b.y_pred, b.innovation, b.innovation_cov, b.u
    n = b.ship_ids.size
    idx = present_slots(d)
    y = np.zeros((n, 3))
    e = np.zeros((n, 3))
    s = np.tile(np.eye(3), (n, 1, 1))
    u = np.zeros((n, 3))
    y[:, idx] = b.y_pred
    e[:, idx] = b.innovation
    s[:, np.array(idx)[:, None], np.array(idx)[None, :]] = b.innovation_cov
    u[:, :q] = b.u
    return y, e, s, u
