"""The ship with its additive disturbance as states (Eqs. 10.21-10.23) and the coastal radar.

State (12,), the chapter's order: x = [eta (3), d (3), eta_dot (3), d_dot (3)] with

.. math::

    \\dot\\eta = \\dot\\eta, \\quad \\dot d = \\dot d, \\quad
    \\ddot\\eta = a(\\eta, \\dot\\eta, \\tau + d), \\quad \\ddot d = 0 \\;(+\\text{noise}),

a the earth-frame acceleration of :func:`fdi_service.models.ship.dynamics` (10.13-10.17 with
the corrections' J, C, F) and d an earth-frame force [N, N, N m]. Integrated by RK4 over one
sample with the exact Jacobian of that step (chain rule through the stages).

Measurements (10.24-10.28): position and heading, and the distance of the ship's reference
point i (body coordinates x'_i, y'_i) from a coastal reference plane (normal distance P_r,
normal angle P_n):

.. math::

    x_i = x + x'_i \\sin\\psi + y'_i \\cos\\psi, \\quad
    y_i = y - x'_i \\cos\\psi + y'_i \\sin\\psi, \\quad
    d^1 = P_r - x_i \\cos P_n - y_i \\sin P_n,

whose heading derivative is -[x'_i cos(psi - P_n) - y'_i sin(psi - P_n)] (docs/corrections.md; the
chapter's alpha_43 lacks the minus sign and mixes psi_n into the sine).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fdi_service.models.ship import dynamics, jacobian, rk4, rotation

Array = npt.NDArray[np.float64]
N_AUG = 12
_ETA, _D, _ETA_DOT, _D_DOT = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)


def _ship_state(x: Array) -> Array:
    return np.concatenate([x[..., _ETA], x[..., _ETA_DOT]], axis=-1)


def augmented_dynamics(x: Array, u: Array, m_inv: Array, d_mat: Array) -> Array:
    """dx/dt of the 12-state model, shape (..., 12); u the earth-frame input [N, N, N m]."""
    f = dynamics(_ship_state(x), u + x[..., _D], m_inv, d_mat)
    out = np.zeros_like(x)
    out[..., _ETA] = x[..., _ETA_DOT]
    out[..., _D] = x[..., _D_DOT]
    out[..., _ETA_DOT] = f[..., 3:6]
    return out


def augmented_jacobian(x: Array, u: Array, m_inv: Array, d_mat: Array) -> Array:
    """d(augmented_dynamics)/dx, shape (..., 12, 12)."""
    j6 = jacobian(_ship_state(x), u + x[..., _D], m_inv, d_mat)
    r = rotation(x[..., 2])
    a = np.zeros((*x.shape[:-1], N_AUG, N_AUG))
    a[..., _ETA, _ETA_DOT] = np.eye(3)
    a[..., _D, _D_DOT] = np.eye(3)
    a[..., _ETA_DOT, _ETA] = j6[..., 3:6, 0:3]
    a[..., _ETA_DOT, _ETA_DOT] = j6[..., 3:6, 3:6]
    a[..., _ETA_DOT, _D] = r @ m_inv @ np.swapaxes(r, -1, -2)  # the acceleration per force
    return a


def augmented_rk4(
    x: Array, u: Array, m_inv: Array, d_mat: Array, dt: float, *, with_jacobian: bool = False
) -> tuple[Array, Array | None]:
    """One RK4 step of the 12-state model (:func:`fdi_service.models.ship.rk4`); the exact
    Jacobian of the step if asked."""
    return rk4(
        lambda y: augmented_dynamics(y, u, m_inv, d_mat),
        x,
        dt,
        (lambda y: augmented_jacobian(y, u, m_inv, d_mat)) if with_jacobian else None,
    )


@dataclass(frozen=True)
class CoastalRadar:
    """A coastal reference plane and the ship's reference point (Fig. 10.3).

    plane_distance : P_r, normal distance of the plane from the origin [m].
    plane_angle : P_n, angle of the plane's normal to the x axis [rad].
    point : (x'_i, y'_i), the reference point (e.g. the bridge) in body coordinates [m].
    """

    plane_distance: float = 3000.0
    plane_angle: float = 0.3
    point: tuple[float, float] = (10.0, 2.0)

    def measure(self, x: Array) -> Array:
        """gamma(x) of Eq. 10.26: [x, y, psi, d1], shape (..., 4) [m, m, rad, m]."""
        psi = x[..., 2]
        xi, yi = self.point
        s, c = np.sin(psi), np.cos(psi)
        px = x[..., 0] + xi * s + yi * c
        py = x[..., 1] - xi * c + yi * s
        d1 = self.plane_distance - px * np.cos(self.plane_angle) - py * np.sin(self.plane_angle)
        return np.stack([x[..., 0], x[..., 1], psi, d1], axis=-1)

    def jacobian(self, x: Array) -> Array:
        """d gamma / dx (Eq. 10.28, corrected), shape (..., 4, n) for n-dim states."""
        psi = x[..., 2]
        xi, yi = self.point
        pn = self.plane_angle
        out = np.zeros((*x.shape[:-1], 4, x.shape[-1]))
        out[..., 0, 0] = out[..., 1, 1] = out[..., 2, 2] = 1.0
        out[..., 3, 0] = -np.cos(pn)
        out[..., 3, 1] = -np.sin(pn)
        out[..., 3, 2] = -(xi * np.cos(psi - pn) - yi * np.sin(psi - pn))
        return out
