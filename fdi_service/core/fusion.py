"""Fuzzy (Takagi-Sugeno) weighting of local filter estimates, Eq. 10.165.

Rule ``l`` has a Gaussian membership in each plane coordinate,

.. math::

    \\mu_l(x, y) = \\exp(-((x - c_{x,l})/v)^2) \\exp(-((y - c_{y,l})/v)^2),
    \\qquad w_l = \\mu_l / \\sum_j \\mu_j ,

normalised over the filters that track the ship. Computed in the log domain so that a ship far
from every centre does not underflow to 0/0.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .errors import DimensionError

Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def log_memberships(pos: Array, centres: Array, spread: float) -> Array:
    """Log of the rule memberships.

    Parameters
    ----------
    pos : (n, 2) array
        Plane positions x, y [m].
    centres : (L, 2) array
        Rule centres c_x, c_y [m].
    spread : float
        Membership spread v [m].

    Returns
    -------
    (n, L) array
        :math:`\\log \\mu_l` [-].
    """
    pos = np.asarray(pos, float)
    centres = np.asarray(centres, float)
    if pos.ndim != 2 or pos.shape[1] != 2 or centres.ndim != 2 or centres.shape[1] != 2:
        raise DimensionError(f"pos {pos.shape} and centres {centres.shape} must be (n,2), (L,2)")
    d = (pos[:, None, :] - centres[None, :, :]) / spread
    return -np.sum(d * d, axis=2)


def weights(pos: Array, centres: Array, spread: float, mask: BoolArray | None = None) -> Array:
    """Normalised fuzzy weights :math:`w_l` (Eq. 10.165), zero where ``mask`` is False.

    Parameters
    ----------
    pos : (n, 2) array
        Plane positions [m].
    centres : (L, 2) array
        Rule centres [m].
    spread : float
        Membership spread v [m].
    mask : (n, L) bool array, optional
        Which filters contribute for each ship (those that track it). Rows with no True entry
        get all-zero weights.

    Returns
    -------
    (n, L) array
        Weights summing to 1 over the masked filters [-].
    """
    lm = log_memberships(pos, centres, spread)
    if mask is not None:
        lm = np.where(mask, lm, -np.inf)
    top = np.max(lm, axis=1, keepdims=True)
    ok = np.isfinite(top)
    e = np.exp(lm - np.where(ok, top, 0.0))
    tot = e.sum(axis=1, keepdims=True)
    return np.where(ok, e / np.where(tot > 0, tot, 1.0), 0.0)


def output_centre_gradient(pos: Array, centres: Array, spread: float, w: Array) -> Array:
    """Factor of the TS output's gradient with respect to the rule centres.

    For :math:`\\hat y = \\sum_l w_l \\bar y_l`,

    .. math::

        \\frac{\\partial \\hat y}{\\partial c_{d,l}} =
        w_l \\frac{2 (p_d - c_{d,l})}{v^2} (\\bar y_l - \\hat y),

    derived from the normalised weights. The chapter's Eq. 10.217 drops the cross terms of the
    normalisation and divides by v instead of v^2 (corrections §5); this form is checked against
    finite differences in the tests.

    Parameters
    ----------
    pos : (n, 2) array
        Antecedent positions [m].
    centres : (L, 2) or (n, L, 2) array
        Rule centres [m]; (n, L, 2): each ship's own rules (those it is weighed by, as
        :func:`fdi_service.core.blocks.active_rules` lists them).
    spread : float
        Membership spread v [m].
    w : (n, L) array
        Weights at ``pos`` (from :func:`weights`), of the rules of ``centres``.

    Returns
    -------
    (n, L, 2) array
        :math:`w_l \\cdot 2 (p_d - c_{d,l}) / v^2` [1/m]; multiply by
        :math:`(\\bar y_l - \\hat y)` to get the gradient.
    """
    d = pos[:, None, :] - (centres if centres.ndim == 3 else centres[None, :, :])
    return w[:, :, None] * 2.0 * d / spread**2


def wrap_angle(a: Array) -> Array:
    """Wrap angles to (-pi, pi] [rad]."""
    return np.asarray(np.pi - np.mod(np.pi - np.asarray(a, float), 2 * np.pi))
