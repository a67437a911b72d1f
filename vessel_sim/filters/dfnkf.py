"""Derivative-free nonlinear Kalman filter as disturbance observer (Eqs. 10.105-10.116).

After the flatness-based linearisation (:mod:`vessel_sim.control.flatness`) the hovercraft is,
in the flat coordinates, two chains of four integrators driven by the new inputs nu and by
unknown disturbances; modelling each disturbance by two more integrators (docs/corrections.md):

.. math::

    z_1' = z_2,\\ z_2' = z_3,\\ z_3' = z_4,\\ z_4' = \\nu_1 + z_{d,1},\\
    z_{d,1}' = z_{d,2},\\ z_{d,2}' = w

and the same for y with z_{d,3}, z_{d,4}: a linear model of 12 states (x, x', x'', x''', y,
..., y''', z_d1 ... z_d4), measured through C = [e1; e5] (the positions; the chapter's 10.111
needs 12 columns). The filter is the standard KF on its exact discretisation (A_d = expm(A Ts),
B_d by the augmented exponential) -- no Jacobians, hence "derivative-free" -- with the update
of docs/corrections.md: K = P^- C^T (C P^- C^T + R)^-1, z = z^- + K (y - C z^-), P = P^- - K C P^-,
P^-(k+1) = A_d P A_d^T + Q. The controller compensates with the estimates z_d1, z_d3.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy import linalg

Array = npt.NDArray[np.float64]
N_DF = 12


def canonical_model(ts: float) -> tuple[Array, Array, Array]:
    """A_d (12, 12), B_d (12, 2) and C (2, 12) of the extended canonical form."""
    a = np.zeros((N_DF, N_DF))
    b = np.zeros((N_DF, 2))
    for base, dist in ((0, 8), (4, 10)):
        for j in range(3):
            a[base + j, base + j + 1] = 1.0
        a[base + 3, dist] = 1.0  # the disturbance enters the fourth derivative
        a[dist, dist + 1] = 1.0
        b[base + 3, 0 if base == 0 else 1] = 1.0
    big = np.zeros((N_DF + 2, N_DF + 2))
    big[:N_DF, :N_DF], big[:N_DF, N_DF:] = a, b
    e = linalg.expm(big * ts)
    c = np.zeros((2, N_DF))
    c[0, 0] = c[1, 4] = 1.0
    return e[:N_DF, :N_DF], e[:N_DF, N_DF:], c


class DerivativeFreeKF:
    """The DFNKF of the module docstring.

    Parameters
    ----------
    ts : float
        Sampling period [s].
    q : (12, 12) array
        Process noise per step; ``r`` (2, 2) the position noise [m^2].
    z0 : (12,) array
        Initial estimate (flat states from the initial state, disturbances 0); ``p0`` its
        covariance.
    """

    def __init__(self, ts: float, q: Array, r: Array, z0: Array, p0: Array) -> None:
        self.a, self.b, self.c = canonical_model(ts)
        self.q, self.r = np.asarray(q, float), np.asarray(r, float)
        self.z = np.array(z0, float)
        self.p = np.array(p0, float)

    def update(self, y: Array) -> Array:
        """Measurement update with the measured position y (2,); returns the estimate."""
        s = self.c @ self.p @ self.c.T + self.r
        k = np.linalg.solve(s, self.c @ self.p).T
        self.z = self.z + k @ (np.asarray(y, float) - self.c @ self.z)
        self.p = self.p - k @ self.c @ self.p
        self.p = 0.5 * (self.p + self.p.T)
        return self.z

    def predict(self, nu: Array) -> None:
        """Time update with the applied flat inputs nu (2,) (the fourth derivatives)."""
        self.z = self.a @ self.z + self.b @ np.asarray(nu, float)
        self.p = self.a @ self.p @ self.a.T + self.q

    @property
    def disturbance(self) -> Array:
        """Estimated disturbances on x^(4) and y^(4) [m/s^4]."""
        return self.z[[8, 10]]
