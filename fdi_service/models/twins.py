"""Filter twins for the physical-parameter local test (beyond the chapter).

The same local approach as the fused test, with theta = a local filter's physical model
parameters (m11 ... d33, as relative changes) instead of ARMAX coefficients. For each local
filter the monitor runs twins of it -- Kalman filters of the descriptor's model fed with the
filter's own measurements and inputs -- one nominal and one per parameter, perturbed by
``STEP``; their innovation differences are the sensitivities G_k = d eps_k / d theta
(finite differences, 3 x P per sample). The primary residual is the efficient score of the
filter's *own* innovations,

.. math::  H_k = G_k^T S_k^{-1} \\varepsilon_k, \\qquad J_k^T J_k = G_k^T S_k^{-1} G_k,

zero-mean while the filter runs its nominal model; a relative change delta of parameter j
shifts its mean by (M delta)_j. Calibration and the window covariance V are those of
:mod:`fdi_service.core.lsa`. Per (filter, parameter) the monitor runs the *marginal* 1-dof
score test t_j = X_j^2 / V_jj -- the single-fault hypothesis, the other parameters nominal;
the sensitivity test through the full V^-1 over-rejected (mean 1.1-1.7 for dof 1 against
0.8-1.4 for the marginal, figure-eight, N = 500) -- the estimate
delta_hat_j = X_j / (sqrt(N) M_jj) with a 95 % interval 1.96 sqrt(V_jj) / (sqrt(N) |M_jj|),
and the smallest change detected with probability 0.9,
(sqrt(chi2_1,1-a) + z_0.9) sqrt(V_jj) / (sqrt(N) |M_jj|). Where the filters share their
ships, each filter's score is first contrasted with the same parameter's scores of the others
(:mod:`fdi_service.core.contrast`), which removes the ships' common random motion.

The twins of the model kind ``ship3dof`` (:mod:`fdi_service.models.kinds`) run the filter code
(:mod:`fdi_service.models.kalman`, pure numpy): a user's own filter of the same model kind
differs in details (initialisation, integration), which changes the twins' innovations a
little but hardly their sensitivities, and the score uses the filter's own innovations.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from .kalman import GridKalmanFilters
from .ship import ShipParameters

Array = npt.NDArray[np.float64]
STEP = 1e-3  # relative perturbation of the finite-difference twins


class TwinBank:
    """The nominal twin and one perturbed twin per parameter of one local filter.

    Parameters
    ----------
    nominal : ShipParameters
        The filter's nominal model (its descriptor's parameters).
    params : tuple of str
        The parameters perturbed by ``STEP`` (one twin each).
    q : (6, 6) array
        The filter's process noise covariance per step (SI units).
    r : (3, 3) array
        The filter's measurement noise covariance [m^2, m^2, rad^2].
    ts : float
        Sampling period [s].
    """

    def __init__(
        self, nominal: ShipParameters, params: tuple[str, ...], q: Array, r: Array, ts: float
    ) -> None:
        self.params = params
        models = [nominal] + [nominal.changed(p, STEP) for p in params]
        #: the twins: a grid of Kalman filters, one "filter" per model
        self.filters = GridKalmanFilters(models, 0, q, r, ts)

    @property
    def p(self) -> int:
        return len(self.params)

    def step(
        self, slots: npt.NDArray[np.intp], z: Array, u: Array, n_slots: int
    ) -> tuple[npt.NDArray[np.bool_], Array, npt.NDArray[np.int64]]:
        """Advance the twins with the filter's measurements z (n, 3) and inputs u (n, 3).

        Returns which of the n ships have twin outputs this step, the sensitivities
        G (n, 3, P) per unit relative change, and the twins' track ages (n,).
        """
        if n_slots > self.filters.n_ships:
            self.filters.resize(max(n_slots, 2 * self.filters.n_ships))
        out = self.filters.step_slots(slots, z, u)
        eps = out.innovation[:, slots]
        g = np.moveaxis((eps[1:] - eps[0]) / STEP, 0, -1)
        return out.tracked[0, slots], g, out.track_age[0, slots]


def score(g: Array, innovation: Array, cov: Array) -> tuple[Array, Array]:
    """Primary residuals H (n, P) and the summed G^T S^-1 G (P, P) of a step's samples."""
    s_inv_eps = np.linalg.solve(cov, innovation[..., None])[..., 0]
    s_inv_g = np.linalg.solve(cov, g)
    return np.einsum("nip,ni->np", g, s_inv_eps), np.einsum("nip,niq->pq", g, s_inv_g)
