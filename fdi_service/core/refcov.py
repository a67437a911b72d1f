"""The reference covariance S of the local approach's primary residuals (Eq. 10.199): the
lag depth, the lag sums within tracks, the clipping to a positive definite S. Split from
:mod:`fdi_service.core.lsa`, whose :func:`~fdi_service.core.lsa.calibrate` calls it. Pure
numpy."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .errors import CalibrationError
from .lags import choose_lag_depth, lag_products, lagged_covariance, window_covariance

__all__ = ["clip_relative", "lag_depth_of", "make_pd", "reference_covariances"]

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


def clip_relative(s: Array, g0: Array, share: float) -> Array:
    """``s`` with the eigenvalues of D^-1/2 s D^-1/2 (D = diag g0) raised to ``share``: every
    direction keeps at least that share of its lag-0 variance (so every V_jj >= share g0_jj)."""
    d = np.sqrt(np.diag(g0))
    r = 0.5 * (s + s.T) / np.outer(d, d)
    vals, vecs = np.linalg.eigh(r)
    r = (vecs * np.maximum(vals, share)) @ vecs.T
    return np.asarray(r * np.outer(d, d))


def make_pd(s: Array, floor: float | None = None) -> tuple[Array, bool]:
    """Symmetrise; clip eigenvalues below ``floor`` (default 1e-10 of the largest).

    The eigenvalues alone tell whether any is below; the eigenvectors, which cost 2.5x as
    much (0.25 s against 0.10 s for a window's covariance on an 8 x 8 grid, p = 1,104), are
    computed only where one is.
    """
    s = 0.5 * (s + s.T)
    vals = np.linalg.eigvalsh(s)
    low = floor if floor is not None else 1e-10 * max(float(vals.max()), np.finfo(float).tiny)
    if vals.min() >= low:
        return s, False
    vals, vecs = np.linalg.eigh(s)
    if floor is None:
        floor = 1e-10 * max(float(vals.max()), np.finfo(float).tiny)
    if vals.min() >= floor:
        return s, False
    vals = np.maximum(vals, floor)
    return (vecs * vals) @ vecs.T, True


def reference_covariances(
    hc: Array,
    track: IntArray,
    step: IntArray,
    lag_depth: int,
    window_steps: float | None,
    samples_per_step: float | None,
    var_floor: Array,
) -> tuple[Array, Array, Array | None, bool, float, str]:
    """S of a window and the long-run S of centred reference residuals ``hc`` (see
    :func:`fdi_service.core.lsa.calibrate`; ``var_floor`` added to the lag-0 covariance),
    the lag products kept (or None), whether S was clipped, the eigenvalue floor it was
    clipped to, and what was done (appended to the calibration's reason).

    The truncated sum of Eq. 10.199 need not be positive definite; eigenvalues below a tenth
    of the smallest eigenvalue of the lag-0 covariance (positive definite) are clipped to it:
    those directions' long-run variance is not resolved by the data. CalibrationError where
    the lag-0 covariance is singular (linearly dependent residuals).
    """
    s0 = hc.T @ hc / hc.shape[0] + np.diag(var_floor)
    floor = 0.1 * float(np.linalg.eigvalsh(s0).min())
    if floor <= 0:
        raise CalibrationError("the reference primary residuals are linearly dependent")
    how = ""
    # with per-window lengths, the lag products give both the long-run S and every window's
    gammas = None
    if window_steps is not None and samples_per_step is not None and lag_depth > 0:
        gammas = lag_products(hc, track, step, lag_depth)
        gammas[0] += np.diag(var_floor)
        g = gammas[1:].sum(axis=0)
        s_long, reg = make_pd(gammas[0] + g + g.T, floor)
    else:
        s_long, reg = make_pd(
            lagged_covariance(hc, track, step, lag_depth) + np.diag(var_floor), floor
        )
    if reg:
        how += "; indefinite directions of S clipped"
    s_win = s_long
    if gammas is not None and window_steps is not None:
        s_win, _ = make_pd(window_covariance(gammas, window_steps), floor)
        how += "; lags weighted 1 - m/T, T = each window's own length"
    elif window_steps is not None and lag_depth > 0:
        s_win, _ = make_pd(
            lagged_covariance(hc, track, step, lag_depth, window_steps=window_steps)
            + np.diag(var_floor),
            floor,
        )
        how += f"; lags weighted 1 - m/T for windows of T = {window_steps:.0f} steps"
    return s_win, s_long, gammas, reg, floor, how


def lag_depth_of(
    hc: Array,
    track: IntArray,
    step: IntArray,
    lag_depth: int | None,
    max_lag: int,
    focus: npt.ArrayLike | None,
) -> tuple[int, str]:
    """I and why: the configured one, else chosen from the (focus components of the)
    centred residuals ``hc`` (:func:`fdi_service.core.lags.choose_lag_depth`)."""
    if lag_depth is not None:
        return lag_depth, f"fixed by configuration (I = {lag_depth})"
    sub = hc if focus is None else hc[:, np.asarray(focus)]
    depth, reason = choose_lag_depth(sub, track, step, max_lag=max_lag)
    if focus is not None:
        reason = f"on the {sub.shape[1]} tested components: {reason}"
    return depth, reason
