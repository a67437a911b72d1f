"""The underactuated surface vessel / hovercraft of Eqs. 10.39 and 10.117-10.119.

State x = [x, y, psi, u, v, r] (earth position [m], heading [rad], body surge and sway
velocities [m/s], yaw rate [rad/s]); inputs [tau_u, tau_r] (surge and yaw accelerations,
[m/s^2], [rad/s^2]); no sway actuator:

.. math::

    \\dot x = u\\cos\\psi - v\\sin\\psi,\\quad \\dot y = u\\sin\\psi + v\\cos\\psi,\\quad
    \\dot\\psi = r,\\quad \\dot u = v r + \\tau_u,\\quad \\dot v = -u r - \\beta v,\\quad
    \\dot r = \\tau_r.

beta = d22 / m22 [1/s] (docs/corrections.md; the chapter's beta = 15 is a tuning value).
The chapter's
drift vector in 10.117 has a spurious extra row (an "r" listed twice): 10.119 is the right one.
Reference states from the flat outputs (x, y) (Section 10.3): psi = atan2(y'' + beta y',
x'' + beta x'), valid while tau_u + beta u > 0.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .ship import CYBERSHIP_II, ShipParameters, rk4

Array = npt.NDArray[np.float64]
#: beta of CyberShip II, d22 / m22 [1/s]
BETA_CYBERSHIP = CYBERSHIP_II.d22 / CYBERSHIP_II.m22


def usv_dynamics(x: Array, tau: Array, beta: float | Array) -> Array:
    """dx/dt of Eq. 10.119, shape (..., 6); tau (..., 2)."""
    psi, u, v, r = x[..., 2], x[..., 3], x[..., 4], x[..., 5]
    c, s = np.cos(psi), np.sin(psi)
    return np.stack(
        [
            u * c - v * s,
            u * s + v * c,
            r,
            v * r + tau[..., 0],
            -u * r - beta * v,
            tau[..., 1],
        ],
        axis=-1,
    )


def usv_jacobians(x: Array, beta: float | Array) -> tuple[Array, Array]:
    """A = df/dx (Eq. 10.123) and B = g (Eq. 10.122) at x (..., 6), shapes (..., 6, 6) and
    (..., 6, 2); ``beta`` a float or an array broadcasting against x[..., 0]."""
    psi, u, v, r = x[..., 2], x[..., 3], x[..., 4], x[..., 5]
    c, s = np.cos(psi), np.sin(psi)
    a = np.zeros((*x.shape[:-1], 6, 6))
    a[..., 0, 2], a[..., 0, 3], a[..., 0, 4] = -u * s - v * c, c, -s
    a[..., 1, 2], a[..., 1, 3], a[..., 1, 4] = u * c - v * s, s, c
    a[..., 2, 5] = 1.0
    a[..., 3, 4], a[..., 3, 5] = r, v
    a[..., 4, 3], a[..., 4, 4], a[..., 4, 5] = -r, -beta, -u
    b = np.zeros((*x.shape[:-1], 6, 2))
    b[..., 3, 0] = b[..., 5, 1] = 1.0
    return a, b


def usv_rk4(x: Array, tau: Array, beta: float, dt: float) -> Array:
    """One RK4 step with zero-order-held input (:func:`fdi_service.models.ship.rk4`)."""
    return rk4(lambda y: usv_dynamics(y, tau, beta), x, dt)[0]


def usv_rk4_step(x: Array, tau: Array, beta: float | Array, dt: float) -> tuple[Array, Array]:
    """One RK4 step of x (..., 6) under tau (..., 2) and the exact Jacobian of the step
    (..., 6, 6), chained through the stages (the local EKF's transition matrix)."""
    step, jac = rk4(
        lambda y: usv_dynamics(y, tau, beta), x, dt, lambda y: usv_jacobians(y, beta)[0]
    )
    assert jac is not None
    return step, jac


def usv_parameters(beta: float) -> ShipParameters:
    """The USV of Eq. 10.119 in the 3-DOF ship's parameters: M = I (the inputs are
    accelerations), D = diag(0, beta, 0), so beta = d22 / m22 is its one physical parameter.

    The two models differ beyond the parameters: the USV's body frame carries the rigid-body
    Coriolis terms (v r, -u r), the ship of Eq. 10.12 does not, and the USV's input is in
    the body frame; a filter's descriptor says which model it runs (``model_kind``).
    """
    return ShipParameters(
        m11=1.0, m22=1.0, m23=0.0, m33=1.0, d11=0.0, d22=float(beta), d23=0.0, d32=0.0, d33=0.0
    )


def flat_reference(p: Array, dp: Array, ddp: Array, dddp: Array, beta: float) -> Array:
    """Reference states (..., 6) from the flat outputs and their derivatives (..., 2).

    With a = p'' + beta p' the heading is psi = atan2(a_y, a_x) and its rate
    r = (a_x a_y' - a_y a_x') / |a|^2; u, v are the velocity p' in the body frame.
    """
    a = ddp + beta * dp
    da = dddp + beta * ddp
    psi = np.arctan2(a[..., 1], a[..., 0])
    r = (a[..., 0] * da[..., 1] - a[..., 1] * da[..., 0]) / np.sum(a * a, axis=-1)
    c, s = np.cos(psi), np.sin(psi)
    u = c * dp[..., 0] + s * dp[..., 1]
    v = -s * dp[..., 0] + c * dp[..., 1]
    return np.stack([p[..., 0], p[..., 1], psi, u, v, r], axis=-1)
