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

The twins implement the descriptor's model kind ``ship3dof`` with the simulator's filter code
(:mod:`vessel_sim.filters.kalman`, pure numpy): a user's own filter of the same model kind
differs in details (initialisation, integration), which changes the twins' innovations a
little but hardly their sensitivities, and the score uses the filter's own innovations.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from vessel_sim.filters.kalman import GridKalmanFilters
from vessel_sim.models.ship import ShipParameters

from .schema import PHYSICAL_PARAMETERS, FilterDescriptor

Array = npt.NDArray[np.float64]
STEP = 1e-3  # relative perturbation of the finite-difference twins


class TwinBank:
    """The nominal twin and one perturbed twin per parameter of one local filter."""

    def __init__(self, d: FilterDescriptor, params: tuple[str, ...] = PHYSICAL_PARAMETERS):
        if d.model_kind != "ship3dof":
            raise ValueError(f"no twin for model kind {d.model_kind!r}")
        self.params = params
        nominal = ShipParameters(**{p: d.parameters[p] for p in PHYSICAL_PARAMETERS})
        models = [nominal] + [nominal.changed(p, STEP) for p in params]
        self.kf = GridKalmanFilters(
            models, 0, np.asarray(d.process_noise), np.asarray(d.measurement_noise), d.ts
        )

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
        if n_slots > self.kf.n_ships:
            self.kf.resize(max(n_slots, 2 * self.kf.n_ships))
        nt, cap = self.kf.n_filters, self.kf.n_ships
        zz = np.zeros((nt, cap, 3))
        zz[:, slots] = z
        uu = np.zeros((cap, 3))
        uu[slots] = u
        cover = np.zeros((nt, cap), bool)
        cover[:, slots] = True
        out = self.kf.step(zz, uu, cover)
        eps = out.innovation[:, slots]
        g = np.moveaxis((eps[1:] - eps[0]) / STEP, 0, -1)
        return out.tracked[0, slots], g, out.track_age[0, slots]


def score(g: Array, innovation: Array, cov: Array) -> tuple[Array, Array]:
    """Primary residuals H (n, P) and the summed G^T S^-1 G (P, P) of a step's samples."""
    s_inv_eps = np.linalg.solve(cov, innovation[..., None])[..., 0]
    s_inv_g = np.linalg.solve(cov, g)
    return np.einsum("nip,ni->np", g, s_inv_eps), np.einsum("nip,niq->pq", g, s_inv_g)


def linearised_model(
    d: FilterDescriptor, surge_speed: float
) -> tuple[Array, Array, Array, Array, Array]:
    """The descriptor's discrete model linearised at a straight cruise, heading 0.

    Operating point: surge ``surge_speed`` [m/s], no sway or yaw rate, the input that holds
    it (u = D nu). Returns A (6, 6), the exact Jacobian of the filter's RK4 step, B (6, 3) by
    central differences, C = [I 0] (3, 6), and the descriptor's Q (6, 6) and R (3, 3).
    """
    from vessel_sim.models.ship import rk4_step

    p = ShipParameters(**{q: d.parameters[q] for q in PHYSICAL_PARAMETERS})
    m_inv, dmp = p.model_matrices()
    x0 = np.array([0.0, 0.0, 0.0, surge_speed, 0.0, 0.0])
    u0 = dmp @ x0[3:]
    _, a = rk4_step(x0, u0, m_inv, dmp, d.ts, with_jacobian=True)
    assert a is not None
    b = np.zeros((6, 3))
    for j, du in enumerate(1e-3 * np.maximum(np.abs(np.diag(p.mass_matrix())), 1.0)):
        e = np.zeros(3)
        e[j] = du
        hi, _ = rk4_step(x0, u0 + e, m_inv, dmp, d.ts)
        lo, _ = rk4_step(x0, u0 - e, m_inv, dmp, d.ts)
        b[:, j] = (hi - lo) / (2 * du)
    c = np.hstack([np.eye(3), np.zeros((3, 3))])
    return a, b, c, np.asarray(d.process_noise), np.asarray(d.measurement_noise)
