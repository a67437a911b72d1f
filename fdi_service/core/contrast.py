"""Cross-filter contrasts of the physical-parameter score (beyond the chapter).

Local filters whose cells overlap track the same ships. Each has its own sensor, but the
ships' own random motion -- the forces the filters' process noise stands for, and the part
of the environmental force the ships' observers have not caught -- drives the innovations
of *every* filter that tracks them. So the physical-parameter scores of one parameter are
strongly correlated across filters: fault-free, the standardised d11 score of the four
filters of the 2 x 2 benchmark correlates 0.89 between filters over windows of N = 2000 on
the figure-eight (0.48 at N = 500), d33's 0.97. A wrong model in one filter shifts only
that filter's score. Regressing a filter's score on the same parameter's scores of the
other filters (control variates) removes the common part and keeps the shift:

.. math::  \\tilde h_{l,j}(k) = h_{l,j}(k) - \\sum_{c \\ne l} \\beta_{l c, j} h_{c,j}(k),

with beta from the joint covariance of the reference's scores (the best linear predictor
of filter l's score from the controls'). Any fixed beta gives a valid test: the monitor
calibrates the contrast rows themselves (their mean, lag depth and covariance, as for any
primary residual, :func:`fdi_service.core.lsa.calibrate`), so a beta that fits the window
covariance imperfectly costs power, not calibration. The shift of a change delta_j of
filter l's parameter j is that of its own score, sqrt(N) M_jj delta_j, so the estimate of
delta and the 1-dof test keep their form; the variance falls by the share of the score
the other filters explain.

A fault in filter l also shifts the *other* filters' contrasts, by -beta_{c l} times its
shift, so a large fault would drag healthy filters over their thresholds: the monitor
isolates step-down, re-testing the others with the isolated filter removed from their
controls (:func:`contrast_sets`).

This needs the filters to see the same ships: the monitor uses contrasts among the
filters whose reference rows (step, ship) are shared (:func:`common_rows`), and the
filters' own scores elsewhere. With one sensor shared by every filter (the chapter's
setting), healthy filters are copies of each other and the contrasts degenerate; the
calibration refuses them (:class:`fdi_service.core.errors.CalibrationError`) and the
monitor keeps the own scores.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .errors import CalibrationError
from .lags import lagged_covariance

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

#: smallest share of a score's variance a contrast may keep before the filters count as
#: copies of each other (one shared sensor) [-]
MIN_RESIDUAL_SHARE = 1e-3


def common_rows(keys: list[IntArray]) -> tuple[IntArray, list[npt.NDArray[np.intp]]]:
    """The keys every list has (sorted), and where each list holds them.

    Parameters
    ----------
    keys : list of (n_l,) int arrays
        One key per reference row of each filter (e.g. step * ships + ship slot); unique
        within a filter.

    Returns
    -------
    common : (n,) int array
        The keys present in every list, ascending.
    index : list of (n,) int arrays
        index[l][i] is the row of filter l with key common[i].
    """
    if not keys:
        return np.zeros(0, np.int64), []
    common = keys[0]
    for k in keys[1:]:
        common = np.intersect1d(common, k)
    index = []
    for k in keys:
        order = np.argsort(k, kind="stable")
        index.append(order[np.searchsorted(k[order], common)].astype(np.intp))
    return common.astype(np.int64), index


def filter_covariances(
    h: list[Array], track: IntArray, step: IntArray, window_steps: float
) -> Array:
    """(P, L, L): per parameter, the covariance across filters of their window score sums.

    The Bartlett estimate of a window of T = ``window_steps`` steps per track: lags m < T
    weighted 1 - m/T (:func:`fdi_service.core.lsa.lagged_covariance`), which keeps the slow
    common part of the scores that a lag-0 covariance would miss.

    Parameters
    ----------
    h : list of (n, P) arrays
        Centred scores of every filter on the common rows.
    track, step : (n,) int arrays
        Ship and step of each common row (lags are taken within a ship's track).
    window_steps : float
        T, the steps a test window spans per track.
    """
    lags = max(int(np.ceil(window_steps)) - 1, 0)
    return np.stack(
        [
            lagged_covariance(
                np.stack([hl[:, j] for hl in h], axis=1), track, step, lags, window_steps
            )
            for j in range(h[0].shape[1])
        ]
    )


def control_weights(cov: Array, l: int, controls: list[int]) -> Array:
    """beta (len(controls), P): per parameter, the best linear predictor of filter l's
    window score sum from the controls' sums.

    Parameters
    ----------
    cov : (P, L, L) array
        The filters' window covariances (:func:`filter_covariances`).
    l : int
        Index (into ``cov``'s filter axes) of the tested filter.
    controls : list of int
        Indices of the control filters.
    """
    p = cov.shape[0]
    beta = np.zeros((len(controls), p))
    for j in range(p):
        cc, cl = cov[j][np.ix_(controls, controls)], cov[j][controls, l]
        var = cov[j][l, l]
        try:
            beta[:, j] = np.linalg.solve(cc, cl)
        except np.linalg.LinAlgError:
            beta[:, j] = np.nan  # singular: controls that copy each other
        explained = float(cl @ beta[:, j])
        if not var - explained >= MIN_RESIDUAL_SHARE * var:
            raise CalibrationError(
                f"the other filters' scores predict filter {l}'s (parameter {j}) to within "
                f"{100 * MIN_RESIDUAL_SHARE:.1g} % of its variance: the filters are copies of "
                "each other (one shared sensor?)"
            )
    return beta


def contrast(own: Array, controls: Array, beta: Array) -> Array:
    """Contrast rows or sums: own - sum_c beta_c * controls_c, per parameter.

    Parameters
    ----------
    own : (..., P) array
        The tested filter's scores (rows or window sums).
    controls : (C, ..., P) array
        The control filters' scores, in the order of ``beta``.
    beta : (C, P) array
        Control weights (:func:`control_weights`).
    """
    b = beta.reshape(beta.shape[0], *([1] * (controls.ndim - 2)), beta.shape[1])
    return np.asarray(own - (b * controls).sum(axis=0))


def contrast_sets(filters: list[int]) -> list[tuple[int, int | None, list[int]]]:
    """(tested filter, excluded filter or None, controls) of the step-down isolation.

    Each filter against all the others, then against all the others but one (the filter
    isolated first), where a control remains (three filters or more).
    """
    out: list[tuple[int, int | None, list[int]]] = []
    for l in filters:
        others = [c for c in filters if c != l]
        out.append((l, None, others))
        if len(others) >= 2:
            out += [(l, e, [c for c in others if c != e]) for e in others]
    return out
