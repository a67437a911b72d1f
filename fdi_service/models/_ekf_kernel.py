"""Compiled step of the grid's EKF bank (:class:`~fdi_service.models.kalman.GridKalmanFilters`);
its ship derivative also serves the particle filters' time update (:mod:`._pf_kernel`).

One loop over every (filter, ship) slot, compiled by Numba, doing per slot what the stacked
numpy form does for all of them at once -- the same formulas in the same order:

- measurement update (Eq. 10.161): S = C P C^T + R, solved by a 3x3 Cholesky factorisation
  (no inverse), K = P C^T S^-1, x += K eps, Joseph-form P = (I - K C) P (I - K C)^T + K R K^T;
- time update (Eq. 10.162): classical RK4 of the ship model (Eqs. 10.12-10.17) over Ts with
  the exact Jacobian of the discrete map, F = I + h/6 (J1 + 2 J2 + 2 J3 + J4), Jk the stage
  Jacobians chained as in :func:`fdi_service.models.ship.rk4`, and P = F P F^T + Q.

The stage Jacobian A = d f / d x has the block form [[0, I], [a_psi e_3^T, A_v]] (only the
heading column and the velocity block are nonzero in its lower half), so A @ B costs 72
multiply-adds instead of 216; F P F^T is formed on its upper triangle and mirrored.

Why compiled: per slot the update is ~1,500 multiply-adds on 6x6 and 3x3 matrices; numpy's
stacked calls on such small matrices spend most of their time in per-call overhead and
temporaries (about 0.13 M updates/s at 1,000 tracks), where this loop reaches ~1 M/s on one
core (``python -m benchmarks.filter_bank``). The numpy form stays as the reference
(``engine="numpy"``), and the tests check that both agree to rounding.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

Array = np.ndarray

#: LLVM's reassociation, contraction (FMA) and reciprocal flags, but not "no NaN / no inf":
#: a NaN that reaches the kernel stays a NaN instead of being optimised into anything.
_FAST = {"contract", "reassoc", "nsz", "arcp", "afn"}


@njit(cache=True, fastmath=_FAST, nogil=True)
def _deriv(
    x: Array, u: Array, mi: Array, dm: Array, out: Array, jac: Array, with_jac: bool = True
) -> None:
    """dx/dt of the ship (ship.dynamics) into ``out`` and, ``with_jac``, its nonzero Jacobian
    blocks into ``jac`` (3, 4): column 0 = d acc / d psi, columns 1-3 = d acc / d eta_dot."""
    _deriv_trig(x, u, mi, dm, out, jac, with_jac, math.cos(x[2]), math.sin(x[2]))


@njit(cache=True, fastmath=_FAST, nogil=True)
def _deriv_trig(
    x: Array,
    u: Array,
    mi: Array,
    dm: Array,
    out: Array,
    jac: Array,
    with_jac: bool,
    c: float,
    s: float,
) -> None:
    """:func:`_deriv` with c = cos(psi), s = sin(psi) computed by the caller."""
    xd, yd, rr = x[3], x[4], x[5]
    # body-frame input and velocity, R^T u and R^T eta_dot
    ub0 = c * u[0] + s * u[1]
    ub1 = -s * u[0] + c * u[1]
    ub2 = u[2]
    nb0 = c * xd + s * yd
    nb1 = -s * xd + c * yd
    nb2 = rr
    f0 = ub0 - (dm[0, 0] * nb0 + dm[0, 1] * nb1 + dm[0, 2] * nb2)
    f1 = ub1 - (dm[1, 0] * nb0 + dm[1, 1] * nb1 + dm[1, 2] * nb2)
    f2 = ub2 - (dm[2, 0] * nb0 + dm[2, 1] * nb1 + dm[2, 2] * nb2)
    b0 = mi[0, 0] * f0 + mi[0, 1] * f1 + mi[0, 2] * f2
    b1 = mi[1, 0] * f0 + mi[1, 1] * f1 + mi[1, 2] * f2
    b2 = mi[2, 0] * f0 + mi[2, 1] * f1 + mi[2, 2] * f2
    out[0] = xd
    out[1] = yd
    out[2] = rr
    out[3] = c * b0 - s * b1 - rr * yd
    out[4] = s * b0 + c * b1 + rr * xd
    out[5] = b2
    if not with_jac:
        return
    # d/dpsi: dR body + R M^-1 (dR^T u - D dR^T eta_dot), dR^T v = (-s v0 + c v1, -c v0 - s v1, 0)
    du0 = -s * u[0] + c * u[1]
    du1 = -c * u[0] - s * u[1]
    dn0 = -s * xd + c * yd
    dn1 = -c * xd - s * yd
    g0 = du0 - (dm[0, 0] * dn0 + dm[0, 1] * dn1)
    g1 = du1 - (dm[1, 0] * dn0 + dm[1, 1] * dn1)
    g2 = -(dm[2, 0] * dn0 + dm[2, 1] * dn1)
    e0 = mi[0, 0] * g0 + mi[0, 1] * g1 + mi[0, 2] * g2
    e1 = mi[1, 0] * g0 + mi[1, 1] * g1 + mi[1, 2] * g2
    e2 = mi[2, 0] * g0 + mi[2, 1] * g1 + mi[2, 2] * g2
    jac[0, 0] = (-s * b0 - c * b1) + (c * e0 - s * e1)
    jac[1, 0] = (c * b0 - s * b1) + (s * e0 + c * e1)
    jac[2, 0] = e2
    # d/d eta_dot: -R M^-1 D R^T, plus the Coriolis-like terms of the yaw rate
    for j in range(3):
        # column j of R^T is row j of R
        if j == 0:
            t0, t1, t2 = c, -s, 0.0
        elif j == 1:
            t0, t1, t2 = s, c, 0.0
        else:
            t0, t1, t2 = 0.0, 0.0, 1.0
        h0 = dm[0, 0] * t0 + dm[0, 1] * t1 + dm[0, 2] * t2
        h1 = dm[1, 0] * t0 + dm[1, 1] * t1 + dm[1, 2] * t2
        h2 = dm[2, 0] * t0 + dm[2, 1] * t1 + dm[2, 2] * t2
        k0 = mi[0, 0] * h0 + mi[0, 1] * h1 + mi[0, 2] * h2
        k1 = mi[1, 0] * h0 + mi[1, 1] * h1 + mi[1, 2] * h2
        k2 = mi[2, 0] * h0 + mi[2, 1] * h1 + mi[2, 2] * h2
        jac[0, 1 + j] = -(c * k0 - s * k1)
        jac[1, 1 + j] = -(s * k0 + c * k1)
        jac[2, 1 + j] = -k2
    jac[0, 2] -= rr
    jac[0, 3] -= yd
    jac[1, 1] += rr
    jac[1, 3] += xd


@njit(cache=True, fastmath=_FAST, nogil=True)
def _jac_times(jac: Array, b: Array, out: Array) -> None:
    """out = A @ b for the stage Jacobian A of the packed blocks ``jac`` (see _deriv)."""
    for j in range(6):
        out[0, j] = b[3, j]
        out[1, j] = b[4, j]
        out[2, j] = b[5, j]
        for i in range(3):
            out[3 + i, j] = (
                jac[i, 0] * b[2, j]
                + jac[i, 1] * b[3, j]
                + jac[i, 2] * b[4, j]
                + jac[i, 3] * b[5, j]
            )


@njit(cache=True, fastmath=_FAST, nogil=True)
def _rk4_jacobian(
    x: Array, u: Array, mi: Array, dm: Array, h: float, xn: Array, fm: Array, w: Array
) -> None:
    """RK4 step x -> xn and its exact Jacobian fm (as ship.rk4); ``w`` is scratch (8, 6, 6)."""
    k1, k2, k3, k4, xs = w[0, 0], w[0, 1], w[0, 2], w[0, 3], w[0, 4]
    jac = w[1, :3, :4]
    ja, jb, tmp = w[2], w[3], w[4]
    acc = w[5]
    # stage 1
    _deriv(x, u, mi, dm, k1, jac)
    # J1 = A1 (applied to the identity)
    for i in range(6):
        for j in range(6):
            ja[i, j] = 0.0
    for i in range(3):
        ja[i, 3 + i] = 1.0
        ja[3 + i, 2] = jac[i, 0]
        ja[3 + i, 3] = jac[i, 1]
        ja[3 + i, 4] = jac[i, 2]
        ja[3 + i, 5] = jac[i, 3]
    for i in range(6):
        for j in range(6):
            acc[i, j] = ja[i, j]
    # stages 2-4: J_k = A_k (I + c h J_{k-1})
    for stage in range(3):
        cst = h if stage == 2 else 0.5 * h
        kp = k1 if stage == 0 else (k2 if stage == 1 else k3)
        kn = k2 if stage == 0 else (k3 if stage == 1 else k4)
        for i in range(6):
            xs[i] = x[i] + cst * kp[i]
        _deriv(xs, u, mi, dm, kn, jac)
        for i in range(6):
            for j in range(6):
                tmp[i, j] = cst * ja[i, j]
            tmp[i, i] += 1.0
        _jac_times(jac, tmp, jb)
        wgt = 1.0 if stage == 2 else 2.0
        for i in range(6):
            for j in range(6):
                ja[i, j] = jb[i, j]
                acc[i, j] += wgt * jb[i, j]
    for i in range(6):
        xn[i] = x[i] + (h / 6.0) * (k1[i] + 2 * k2[i] + 2 * k3[i] + k4[i])
        for j in range(6):
            fm[i, j] = (h / 6.0) * acc[i, j]
        fm[i, i] += 1.0


@njit(cache=True, fastmath=_FAST, nogil=True)
def _wrap(a: float) -> float:
    """Wrap to (-pi, pi] [rad], as ship.wrap_angle."""
    two_pi = 2.0 * math.pi
    m = (math.pi - a) % two_pi
    return math.pi - m


@njit(cache=True, fastmath=_FAST, nogil=True)
def ekf_bank_step(
    x: Array,
    p: Array,
    tracked: Array,
    age: Array,
    m_inv: Array,
    d: Array,
    q: Array,
    r: Array,
    q_scale: Array,
    r_scale: Array,
    p0: Array,
    z: Array,
    u: Array,
    coverage: Array,
    ts: float,
    out_tracked: Array,
    out_age: Array,
    out_y: Array,
    out_eps: Array,
    out_s: Array,
) -> int:
    """One step of every (filter, ship) slot, in place; returns the number of updates.

    Shapes: x (L, n, 6), p (L, n, 6, 6), tracked/coverage (L, n) bool, age (L, n) int64,
    m_inv/d (L, 3, 3), q (6, 6), r (3, 3), q_scale/r_scale (L,) (filter l runs
    q_scale[l] q and r_scale[l] r), p0 (6, 6), z (L, n, 3), u (n, 3); the outputs are
    the FilterOutput fields (L, n, ...), written for every slot.
    """
    nl, n = tracked.shape
    w = np.empty((8, 6, 6))
    kt = np.empty((3, 6))
    b = np.empty((6, 6))
    fp = np.empty((6, 6))
    fm = np.empty((6, 6))
    xn = np.empty(6)
    count = 0
    for l in range(nl):
        mi = m_inv[l]
        dm = d[l]
        qs = q_scale[l]
        rs = r_scale[l]
        for i in range(n):
            was = tracked[l, i] and coverage[l, i]
            start = coverage[l, i] and not tracked[l, i]
            out_tracked[l, i] = was
            out_age[l, i] = age[l, i]
            pl = p[l, i]
            xl = x[l, i]
            for a in range(3):
                out_y[l, i, a] = xl[a]
                out_eps[l, i, a] = z[l, i, a] - xl[a]
                for c in range(3):
                    out_s[l, i, a, c] = pl[a, c] + rs * r[a, c]
            out_eps[l, i, 2] = _wrap(out_eps[l, i, 2])
            if was:
                s = out_s[l, i]
                # Cholesky S = L L^T (3x3)
                l00 = math.sqrt(s[0, 0])
                l10 = s[1, 0] / l00
                l20 = s[2, 0] / l00
                l11 = math.sqrt(s[1, 1] - l10 * l10)
                l21 = (s[2, 1] - l20 * l10) / l11
                l22 = math.sqrt(s[2, 2] - l20 * l20 - l21 * l21)
                # K^T = S^-1 P[:3, :] by forward and back substitution, column by column
                for j in range(6):
                    y0 = pl[0, j] / l00
                    y1 = (pl[1, j] - l10 * y0) / l11
                    y2 = (pl[2, j] - l20 * y0 - l21 * y1) / l22
                    v2 = y2 / l22
                    v1 = (y1 - l21 * v2) / l11
                    v0 = (y0 - l10 * v1 - l20 * v2) / l00
                    kt[0, j] = v0
                    kt[1, j] = v1
                    kt[2, j] = v2
                e0, e1, e2 = out_eps[l, i, 0], out_eps[l, i, 1], out_eps[l, i, 2]
                for j in range(6):
                    xl[j] += kt[0, j] * e0 + kt[1, j] * e1 + kt[2, j] * e2
                # B = (I - K C) P = P - K P[:3, :]
                for a in range(6):
                    for c in range(6):
                        b[a, c] = pl[a, c] - (
                            kt[0, a] * pl[0, c] + kt[1, a] * pl[1, c] + kt[2, a] * pl[2, c]
                        )
                # P = B (I - K C)^T + K R K^T = B - B[:, :3] K^T + K R K^T
                for a in range(6):
                    kr0 = rs * (kt[0, a] * r[0, 0] + kt[1, a] * r[1, 0] + kt[2, a] * r[2, 0])
                    kr1 = rs * (kt[0, a] * r[0, 1] + kt[1, a] * r[1, 1] + kt[2, a] * r[2, 1])
                    kr2 = rs * (kt[0, a] * r[0, 2] + kt[1, a] * r[1, 2] + kt[2, a] * r[2, 2])
                    for c in range(6):
                        pl[a, c] = (
                            b[a, c]
                            - (b[a, 0] * kt[0, c] + b[a, 1] * kt[1, c] + b[a, 2] * kt[2, c])
                            + (kr0 * kt[0, c] + kr1 * kt[1, c] + kr2 * kt[2, c])
                        )
                tracked[l, i] = True
            elif start:
                for a in range(6):
                    xl[a] = 0.0
                    for c in range(6):
                        pl[a, c] = p0[a, c]
                for a in range(3):
                    xl[a] = z[l, i, a]
                age[l, i] = 0
                tracked[l, i] = True
            else:
                tracked[l, i] = False
                continue
            # time update
            _rk4_jacobian(xl, u[i], mi, dm, ts, xn, fm, w)
            for a in range(6):
                xl[a] = xn[a]
            for a in range(6):
                for c in range(6):
                    acc = 0.0
                    for k in range(6):
                        acc += fm[a, k] * pl[k, c]
                    fp[a, c] = acc
            for a in range(6):
                for c in range(a, 6):
                    acc = qs * q[a, c]
                    for k in range(6):
                        acc += fp[a, k] * fm[c, k]
                    pl[a, c] = acc
                    pl[c, a] = acc
            age[l, i] += 1
            count += 1
    return count
