"""The H-infinity Kalman filter (Eqs. 10.158-10.159), with its positivity check.

Measurement update::

    D(k) = [I - theta W P^-(k) + C^T R^-1 C P^-(k)]^-1
    K(k) = P^-(k) D(k) C^T R^-1
    x(k) = x^-(k) + K(k) (y(k) - C x^-(k))

Time update::

    x^-(k+1) = A x(k) + B u(k)          (or the nonlinear model's step, EKF style)
    P^-(k+1) = A P^-(k) D(k) A^T + Q

theta >= 0 trades mean-square optimality for robustness to the worst-case disturbance;
theta = 0 gives the ordinary Kalman filter (tested against a textbook implementation). The
recursion needs P^-(k)^-1 - theta W + C^T R^-1 C positive definite; it is checked at every
update and a violation raises :class:`HInfinityFilterError` naming the step, never a silent
divergence.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


class HInfinityFilterError(ValueError):
    """theta too large: P^-1 - theta W + C^T R^-1 C is not positive definite."""


class HInfinityKalmanFilter:
    """One H-infinity Kalman filter (module docstring).

    Parameters
    ----------
    x0 : (n,) array
        Initial a-priori estimate; ``p0`` (n, n) its covariance.
    theta : float
        Robustness level (0 = Kalman filter).
    w : (n, n) array, optional
        Weight of the estimation error in the H-infinity criterion (default identity).
    """

    def __init__(self, x0: Array, p0: Array, theta: float = 0.0, w: Array | None = None):
        self.x = np.array(x0, float)
        self.p = np.array(p0, float)
        n = self.x.size
        self.theta = float(theta)
        self.w = np.eye(n) if w is None else np.asarray(w, float)
        self.d = np.eye(n)
        self.steps = 0

    def update(self, y: Array, c: Array, r: Array) -> Array:
        """Measurement update (Eq. 10.158); returns the innovation."""
        n = self.x.size
        r_inv = np.linalg.inv(r)
        info = np.linalg.inv(self.p) - self.theta * self.w + c.T @ r_inv @ c
        if np.linalg.eigvalsh(0.5 * (info + info.T)).min() <= 0:
            raise HInfinityFilterError(
                f"step {self.steps}: P^-1 - theta W + C^T R^-1 C is not positive definite "
                f"(theta = {self.theta:g} too large)"
            )
        self.d = np.linalg.inv(np.eye(n) - self.theta * self.w @ self.p + c.T @ r_inv @ c @ self.p)
        k = self.p @ self.d @ c.T @ r_inv
        e = np.asarray(y, float) - c @ self.x
        self.x = self.x + k @ e
        return e

    def predict(
        self,
        a: Array,
        b: Array,
        u: Array,
        q: Array,
        step: Callable[[Array, Array], Array] | None = None,
    ) -> None:
        """Time update (Eq. 10.159); ``step`` (x, u) -> x' replaces A x + B u if given."""
        self.x = step(self.x, u) if step is not None else a @ self.x + b @ u
        p = a @ self.p @ self.d @ a.T + q
        self.p = 0.5 * (p + p.T)
        self.steps += 1
