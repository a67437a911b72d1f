"""Compiled pieces of the particle filters' cycle (Section 10.2.7, Eqs. 10.29-10.38).

Each loop does per particle what the stacked numpy form did for all of them, with the same
formulas and the same random numbers (the callers draw them from their numpy Generator in
the order the numpy form drew them), so a seeded filter gives the same particles to rounding:

- :func:`reweight`: the radar measurement gamma(x) of Eq. 10.26, the innovation with the
  heading wrapped, the Gaussian log-likelihood (Eqs. 10.33-10.35), the log-weights normalised
  by log-sum-exp (Eq. 10.36) in place, and the effective sample size 1 / sum w^2 (Eq. 10.37);
- :func:`resample_sets`: systematic resampling of m particle sets (one uniform offset per
  set; one merge of the sorted positions with the cumulative weights, where the numpy form
  sorted them in with ``searchsorted``), then the regularisation jitter shaped by each set's
  weighted covariance (a 6x6 Cholesky factor written out, Musso, Oudjane & Le Gland 2001);
- :func:`predict_rows`: the time update of Eq. 10.38, the ship's classical RK4 step of every
  particle (:func:`fdi_service.models.ship.rk4_step`'s arithmetic, no Jacobian) plus the
  process noise L_Q n, in one pass. The stages are written out rather than taken from the
  EKF kernel's Jacobian RK4 with the Jacobian switched off: through that routine's scratch
  views the 1,000-particle step took twice as long.

Why compiled: at N = 1000 the numpy cycle spent most of its 0.47 ms in temporaries of
(N, 4) and (N, 6) arrays, in ``searchsorted`` and in the small matrix products; these loops
touch each particle once (``python -m benchmarks.seed_tables``, Table 10.2).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from fdi_service.models._ekf_kernel import _FAST, _deriv_trig, _wrap

Array = np.ndarray


@njit(cache=True, fastmath=_FAST, nogil=True)
def reweight(
    particles: Array,
    z: Array,
    r_inv: Array,
    point: Array,
    plane: Array,
    logw: Array,
) -> float:
    """Update the log-weights ``logw`` (N,) in place with the measurement z (4,); the ESS.

    particles (N, n) with the pose in columns 0-2 [m, m, rad]; r_inv (4, 4) the inverse
    measurement covariance; point (2,) the radar reference point in body coordinates [m];
    plane (3,) = (P_r [m], cos P_n, sin P_n) of :class:`~vessel_sim.models.augmented.CoastalRadar`.
    Returns 1 / sum w^2 [particles] of the normalised weights.
    """
    n = particles.shape[0]
    xi, yi = point[0], point[1]
    pr, ca, sa = plane[0], plane[1], plane[2]
    e = np.empty(4)
    top = -np.inf
    for i in range(n):
        x, y, psi = particles[i, 0], particles[i, 1], particles[i, 2]
        s = math.sin(psi)
        c = math.cos(psi)
        px = x + xi * s + yi * c
        py = y - xi * c + yi * s
        e[0] = z[0] - x
        e[1] = z[1] - y
        e[2] = _wrap(z[2] - psi)
        e[3] = z[3] - (pr - px * ca - py * sa)
        q = 0.0
        for a in range(4):
            row = 0.0
            for b in range(4):
                row += e[b] * r_inv[b, a]
            q += row * e[a]
        logw[i] -= 0.5 * q
        if logw[i] > top:
            top = logw[i]
    w = np.empty(n)
    total = 0.0
    for i in range(n):
        w[i] = math.exp(logw[i] - top)
        total += w[i]
    shift = top + math.log(total)
    sum_sq = 0.0
    for i in range(n):
        logw[i] -= shift
        sum_sq += w[i] * w[i]
    return total * total / sum_sq


@njit(cache=True, fastmath=_FAST, nogil=True)
def _jitter_factor(cov: Array, dim: int, out: Array) -> None:
    """Lower Cholesky factor of cov + (1e-9 diag(cov) + 1e-30) I into ``out`` (dim, dim)."""
    for j in range(dim):
        for i in range(dim):
            out[i, j] = 0.0
    for j in range(dim):
        acc = cov[j, j] * (1.0 + 1e-9) + 1e-30
        for k in range(j):
            acc -= out[j, k] * out[j, k]
        ljj = math.sqrt(acc) if acc > 0.0 else 0.0
        out[j, j] = ljj
        for i in range(j + 1, dim):
            acc = cov[i, j]
            for k in range(j):
                acc -= out[i, k] * out[j, k]
            out[i, j] = acc / ljj if ljj > 0.0 else 0.0


@njit(cache=True, fastmath=_FAST, nogil=True)
def resample_sets(logw: Array, x: Array, offsets: Array, normals: Array, h: float) -> Array:
    """Systematic resampling of m sets, then the jitter; the new particles (m, N, d).

    logw (m, N) normalised log-weights; x (m, N, d) particles; offsets (m,) the uniform
    draws in [0, 1) that place each set's N equally spaced positions (offset + i) / N;
    normals (m, N, d) standard normal draws for the jitter, scaled by ``h`` times each set's
    weighted covariance factor (``h`` = 0: no jitter, ``normals`` is not read).
    """
    m, n, dim = x.shape
    out = np.empty((m, n, dim))
    w = np.empty(n)
    mean = np.empty(dim)
    dev = np.empty(dim)
    cov = np.empty((dim, dim))
    chol = np.empty((dim, dim))
    for s in range(m):
        for i in range(n):
            w[i] = math.exp(logw[s, i])
        if h > 0.0:  # the weighted mean, then the covariance's lower triangle, a pass each
            mean[:] = 0.0
            cov[:] = 0.0
            for i in range(n):
                for a in range(dim):
                    mean[a] += w[i] * x[s, i, a]
            for i in range(n):
                for a in range(dim):
                    dev[a] = x[s, i, a] - mean[a]
                for a in range(dim):
                    wa = w[i] * dev[a]
                    for b in range(a + 1):
                        cov[a, b] += wa * dev[b]
            _jitter_factor(cov, dim, chol)
        # positions (offset + i) / N against the cumulative weights, the last one forced to 1
        j = 0
        cdf = w[0]
        for i in range(n):
            pos = (offsets[s] + i) / n
            while j < n - 1 and cdf < pos:
                j += 1
                cdf = cdf + w[j] if j < n - 1 else 1.0
            for a in range(dim):
                out[s, i, a] = x[s, j, a]
            if h > 0.0:
                for a in range(dim):
                    acc = 0.0
                    for b in range(a + 1):
                        acc += chol[a, b] * normals[s, i, b]
                    out[s, i, a] += h * acc
    return out


#: largest heading increment [rad] whose sine and cosine :func:`_cos_sin_near` takes from the
#: series: the first omitted terms, |d|^13/13! and |d|^14/14!, are below 1e-22 there
_SERIES_LIMIT = 0.1


@njit(cache=True, fastmath=_FAST, nogil=True)
def _cos_sin_near(c0: float, s0: float, dlt: float, angle: float) -> tuple[float, float]:
    """cos and sin of ``angle`` = psi + dlt from c0 = cos psi, s0 = sin psi [rad].

    An RK4 stage moves the heading by h r, a few hundredths of a radian: the angle-addition
    formulas with Taylor series of the increment give the stage's sine and cosine to rounding
    for a sixth of libm's cost; larger increments go to libm.
    """
    if abs(dlt) > _SERIES_LIMIT:
        return math.cos(angle), math.sin(angle)
    q = dlt * dlt
    sd = dlt * (1 - q / 6 * (1 - q / 20 * (1 - q / 42 * (1 - q / 72 * (1 - q / 110)))))
    cd = 1 - q / 2 * (1 - q / 12 * (1 - q / 30 * (1 - q / 56 * (1 - q / 90 * (1 - q / 132)))))
    return c0 * cd - s0 * sd, s0 * cd + c0 * sd


@njit(cache=True, fastmath=_FAST, nogil=True)
def predict_rows(
    x: Array, u: Array, m_inv: Array, d: Array, h: float, normals: Array, q_chol: Array
) -> Array:
    """RK4 step of every row of x (m, 6) under u (m, 3), plus the noise q_chol @ normals[i].

    The model is M^-1 (3, 3) and D (3, 3), one for all rows; u may be a broadcast view;
    normals (m, 6) standard normal draws; q_chol (6, 6) the lower Cholesky factor of Q.
    """
    m = x.shape[0]
    out = np.empty((m, 6))
    k = np.empty((4, 6))
    xs = np.empty(6)
    jac = np.empty((3, 4))
    for i in range(m):
        xi = x[i]
        ui = u[i]
        c0 = math.cos(xi[2])
        s0 = math.sin(xi[2])
        _deriv_trig(xi, ui, m_inv, d, k[0], jac, False, c0, s0)
        for stage, step in ((1, 0.5 * h), (2, 0.5 * h), (3, h)):
            for j in range(6):
                xs[j] = xi[j] + step * k[stage - 1, j]
            c, s = _cos_sin_near(c0, s0, step * k[stage - 1, 2], xs[2])
            _deriv_trig(xs, ui, m_inv, d, k[stage], jac, False, c, s)
        for j in range(6):
            noise = 0.0
            for b in range(j + 1):
                noise += q_chol[j, b] * normals[i, b]
            out[i, j] = xi[j] + (h / 6.0) * (k[0, j] + 2 * k[1, j] + 2 * k[2, j] + k[3, j]) + noise
    return out
