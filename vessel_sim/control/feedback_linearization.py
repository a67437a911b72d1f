"""Feedback-linearising tracking control of the 3-DOF ship, Eq. 10.18 (corrected form).

.. math::

    \\tau^* = J(\\eta)(\\ddot\\eta_d - K_D \\dot{\\tilde\\eta} - K_P \\tilde\\eta)
              + (C + F)\\dot\\eta - \\hat d, \\qquad \\tau = R^T(\\psi) \\tau^*,

so that the tracking error obeys e_ddot + K_D e_dot + K_P e = 0 (Eq. 10.20) up to the
disturbance estimation error. (C + F) eta_dot is taken from the model itself
(J eta_ddot = u - (C + F) eta_dot for every u) so controller and plant agree exactly. Heading
errors are wrapped to (-pi, pi] (docs/corrections.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from fdi_service.models.ship import dynamics, rotation, wrap_angle

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class FeedbackLinearizingController:
    """Gains K_P [1/s^2] and K_D [1/s] per axis; model matrices M^-1 and D of the ship."""

    kp: Array
    kd: Array
    m: Array
    m_inv: Array
    d: Array

    @classmethod
    def critically_damped(
        cls, m: Array, d: Array, omega: float = 0.05
    ) -> FeedbackLinearizingController:
        """Gains for a critically damped error with natural frequency ``omega`` [rad/s]."""
        return cls(
            kp=np.full(3, omega**2),
            kd=np.full(3, 2 * omega),
            m=m,
            m_inv=np.asarray(np.linalg.inv(m), float),
            d=d,
        )

    def earth_force(
        self, x: Array, eta_d: Array, eta_d_dot: Array, eta_d_ddot: Array, d_hat: Array
    ) -> Array:
        """tau* (n, 3) [N, N, N m] for states x (n, 6) and references (n, 3)."""
        e = x[:, 0:3] - eta_d
        e[:, 2] = wrap_angle(e[:, 2])
        e_dot = x[:, 3:6] - eta_d_dot
        acc_cmd = eta_d_ddot - self.kd * e_dot - self.kp * e
        r = rotation(x[:, 2])
        j = r @ self.m @ np.swapaxes(r, -1, -2)
        free = dynamics(x, np.zeros_like(acc_cmd), self.m_inv, self.d)[:, 3:6]
        return np.einsum("nij,nj->ni", j, acc_cmd - free) - d_hat
