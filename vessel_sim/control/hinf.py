"""Nonlinear H-infinity control of the underactuated vessel (Section 10.4, Eqs. 10.117-10.146).

At every control step the model is linearised at (x(t), u(t - Ts)) (Eqs. 10.121-10.123), the
H-infinity algebraic Riccati equation (docs/corrections.md, the corrected 10.138 / 10.145)

.. math::  A^T P + P A + Q - P\\left(\\frac1r B B^T - \\frac1{\\rho^2} L L^T\\right) P = 0

is solved as a standard CARE with B_eff = [B L], R_eff = diag(r I, -rho^2 I)
(``scipy.linalg.solve_continuous_are``), and u = -(1/r) B^T P (x - x_d) (docs/corrections.md: the
chapter's K = -(1/r) B^T P with u = -K x makes the loop unstable). A solution must be
symmetric positive definite; where none exists -- rho below the smallest feasible value, or a
linearisation that is not stabilisable, as at zero speed, where the sway position cannot be
reached -- :class:`RiccatiInfeasible` says so.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import linalg

from fdi_service.models.usv import usv_jacobians

Array = npt.NDArray[np.float64]


class RiccatiInfeasible(ValueError):
    """No stabilising positive definite solution of the H-infinity Riccati equation."""


def hinf_riccati(a: Array, b: Array, l: Array, q: Array, r: float, rho: float) -> Array:
    """P of the H-infinity ARE (module docstring); raises RiccatiInfeasible."""
    n, m, k = a.shape[0], b.shape[1], l.shape[1]
    if q.shape != (n, n):
        raise ValueError(f"Q {q.shape} does not match A {a.shape}")
    b_eff = np.hstack([b, l])
    r_eff = np.diag(np.r_[np.full(m, r), np.full(k, -(rho**2))])
    try:
        p = linalg.solve_continuous_are(a, b_eff, q, r_eff)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise RiccatiInfeasible(f"no solution for rho = {rho:.4g}: {exc}") from None
    p = 0.5 * (p + p.T)
    if not np.all(np.isfinite(p)) or np.linalg.eigvalsh(p).min() <= 0:
        raise RiccatiInfeasible(f"the solution for rho = {rho:.4g} is not positive definite")
    closed = a - b_eff @ np.linalg.solve(r_eff, b_eff.T) @ p
    if np.linalg.eigvals(closed).real.max() >= 0:
        raise RiccatiInfeasible(f"the solution for rho = {rho:.4g} is not stabilising")
    return np.asarray(p)


def smallest_rho(
    a: Array, b: Array, l: Array, q: Array, r: float, lo: float = 1e-2, hi: float = 1e3
) -> float:
    """The smallest attenuation rho for which the ARE is feasible (bisection, 0.1 %)."""
    try:
        hinf_riccati(a, b, l, q, r, hi)
    except RiccatiInfeasible as exc:
        raise RiccatiInfeasible(f"infeasible even for rho = {hi:g}: not stabilisable") from exc
    while hi / lo > 1.001:
        mid = np.sqrt(lo * hi)
        try:
            hinf_riccati(a, b, l, q, r, mid)
            hi = mid
        except RiccatiInfeasible:
            lo = mid
    return float(hi)


@dataclass
class HInfinityController:
    """Nonlinear H-infinity tracking control of the USV (module docstring).

    beta : sway damping of the model [1/s]; r : input weight; rho : attenuation level;
    q : state weight (6, 6), default identity; L = identity (the chapter's choice). Where the
    Riccati equation has no solution for rho at the current operating point (slow or turning
    sharply), rho is raised by factors of 1.5 up to ``rho_max`` and the level used is kept in
    ``rho_used``; beyond it (e.g. zero speed) RiccatiInfeasible propagates. ``gain`` keeps the
    last feedback gain K = (1/r) B^T P computed, for :meth:`hold`.
    """

    beta: float
    r: float = 1.0
    rho: float = 5.0
    q: Array | None = None
    rho_max: float = 1e3
    rho_used: float = 0.0
    gain: Array | None = None

    def control(self, x: Array, x_ref: Array) -> Array:
        """[tau_u, tau_r] for state x (6,) and reference x_ref (6,)."""
        a, b = usv_jacobians(x, self.beta)
        q = np.eye(6) if self.q is None else self.q
        rho = self.rho
        while True:
            try:
                p = hinf_riccati(a, b, np.eye(6), q, self.r, rho)
                break
            except RiccatiInfeasible:
                # the attenuation this operating point allows is weaker: raise rho (within
                # rho_max) rather than stop; the level used is reported in rho_used
                rho *= 1.5
                if rho > self.rho_max:
                    raise
        self.rho_used = rho
        self.gain = (1.0 / self.r) * b.T @ p
        return self.hold(x, x_ref)

    def hold(self, x: Array, x_ref: Array) -> Array:
        """[tau_u, tau_r] = -K (x - x_ref) with the last gain K computed (heading error
        wrapped): what a caller may apply for a step where :meth:`control` found no
        feasible Riccati solution."""
        if self.gain is None:
            raise RiccatiInfeasible("no feasible gain computed yet")
        e = x - x_ref
        e[2] = np.angle(np.exp(1j * e[2]))
        return np.asarray(-self.gain @ e)
