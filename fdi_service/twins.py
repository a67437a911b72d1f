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
shifts its mean by (M delta)_j. Calibration, the window covariance and the tests are those of
:mod:`fdi_service.core.lsa`; per (filter, parameter) a 1-dof sensitivity test, and the
estimate delta_hat = M_w^{-1} X / sqrt(N) with a 95 % interval from
Cov(delta_hat) = M_w^{-1} V M_w^{-1} / N.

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
