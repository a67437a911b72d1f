"""The exact ARMAX form of a local Kalman filter, derived numerically (corrections §4).

A local filter in predictor form (Eqs. 10.161-10.168),

.. math::

    \\hat x(k+1|k) = A \\hat x(k|k-1) + B u(k) + A K \\varepsilon(k), \\qquad
    \\hat y(k) = C \\hat x(k|k-1),

is, from the inputs (u, eps) to the output y_hat, the transfer function
C (zI - A)^-1 [B, AK] = N(z) / D(z): an ARMAX model whose AR part is the characteristic
polynomial D of A (order 6 for the ship) and whose exogenous and moving-average parts are the
numerators (``scipy.signal.ss2tf``). It is not usable as theta0 (truncating D to three lags
gives a divergent predictor, corrections §4); it serves as a cross-check: the leading numerator
coefficients are the first Markov parameters, C B (the input's effect on the next output)
and C A K (the innovation's), which any ARMAX fitted to the filter's outputs must reproduce
whatever its AR order, because the AR part only involves past outputs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import linalg

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ArmaxForm:
    """D(z) y = N_u(z) u + N_e(z) eps, coefficients in powers of z^-1.

    den : (n + 1,) array, den[0] = 1.
    num_u : (n_y, n_u, n + 1) array, num_u[i, j] the numerator from input j to output i.
    num_e : (n_y, n_y, n + 1) array, the same from the innovations.
    """

    den: Array
    num_u: Array
    num_e: Array

    @property
    def input_gain(self) -> Array:
        """First Markov parameter C B (n_y, n_u): the coefficient of u(k-1) in y(k)."""
        return self.num_u[:, :, 1]

    @property
    def innovation_gain(self) -> Array:
        """C A K (n_y, n_y): the coefficient of eps(k-1) in y(k)."""
        return self.num_e[:, :, 1]


def steady_state_gain(a: Array, c: Array, q: Array, r: Array) -> Array:
    """Filter gain K = P C^T (C P C^T + R)^-1 of the stationary predictor covariance P."""
    p = linalg.solve_discrete_are(a.T, c.T, q, r)
    return np.asarray(np.linalg.solve(c @ p @ c.T + r, c @ p).T)


def exact_armax(a: Array, b: Array, c: Array, k: Array) -> ArmaxForm:
    """ARMAX form of the predictor (module docstring), the transfer functions of (A, G, C).

    Each entry is c_i (zI - A)^-1 g_j = (det(zI - A + g_j c_i) - det(zI - A)) / det(zI - A)
    by the matrix determinant lemma: numerator ``poly(A - g_j c_i) - poly(A)`` over the common
    denominator ``poly(A)``, what ``scipy.signal.ss2tf`` computes (the tests compare the two);
    written out so that the service does not import scipy.signal, which with scipy.stats adds
    ~75 MB to its resident set.

    Parameters
    ----------
    a : (n, n) array
        Discrete transition matrix A.
    b : (n, n_u) array
        Input matrix B.
    c : (n_y, n) array
        Output matrix C.
    k : (n, n_y) array
        Filter gain K (the predictor's gain is A K).
    """
    g = np.concatenate([b, a @ k], axis=1)
    den = np.poly(a)
    num_all = np.array(
        [
            [np.poly(a - np.outer(g[:, j], c[i])) - den for j in range(g.shape[1])]
            for i in range(c.shape[0])
        ]
    )  # (n_y, n_u + n_y, n + 1); fmt: skip
    nu = b.shape[1]
    return ArmaxForm(np.asarray(den), num_all[:, :nu], num_all[:, nu:])


def markov_parameters(a: Array, b: Array, c: Array, k: Array) -> tuple[Array, Array]:
    """C B and C A K directly (what :class:`ArmaxForm` reads off the numerators)."""
    return c @ b, c @ a @ k
