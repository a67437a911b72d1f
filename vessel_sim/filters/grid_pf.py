"""Particle filters as the grid's local filters: the same contract as GridKalmanFilters.

One particle filter per (cell, ship), all stepped together: particles (L, n, N, 6) of the
6-state ship model [x, y, psi, x', y', psi'] with each filter's own parameters, log-weights
(L, n, N). Per step, for the ships a filter tracked before:

- ``y_pred`` = the weighted particle mean of the pose (heading as a circular mean), the
  innovation eps = z - y_pred (heading wrapped) and its covariance S = the weighted particle
  covariance of the pose + R -- what a Kalman filter would publish, so the monitor treats
  both alike;
- weights w proportional to w p(z | particle) (Section 10.2.7, docs/corrections.md), systematic
  resampling of the tracks whose effective size fell below half the particles (one
  compiled pass over all of them, :mod:`._pf_kernel`), then a regularisation jitter shaped
  by each track's covariance (see :mod:`vessel_sim.filters.joint`);
- propagation through the filter's RK4 step plus process noise drawn from Q.

New tracks start at the measurement (position and heading spread by R, velocities by
``p0_velocity``), as in GridKalmanFilters.

Tuning, measured on healthy tracks (4 ships, eight, steps 250-500, seed 3): with 1000
particles and the jitter at 1.0 x Silverman's bandwidth the mean NIS was 2.95 (3 expected)
and the position error of the prediction 0.16 m (the Kalman filter's 0.12 m); with 300
particles 6.8 and 0.46 m; with the jitter at 0.7 x, 4.9 and 0.32 m (the cloud collapses
under the tiny process noise).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
import numpy.typing as npt

from fdi_service.models.kalman import FilterOutput
from fdi_service.models.ship import ShipParameters, wrap_angle

Array = npt.NDArray[np.float64]


def resample(
    logw: Array,
    x: Array,
    rng: np.random.Generator,
    roughening: float,
    engine: Literal["compiled", "numpy"] = "compiled",
) -> Array:
    """Systematically resample m particle sets at once, then regularise.

    logw (m, N) normalised log-weights, x (m, N, d) particles. One uniform offset per set
    places its N equally spaced positions on the cumulative weights. Then a Gaussian jitter
    shaped by each set's weighted covariance, bandwidth ``roughening`` x Silverman's (Musso,
    Oudjane & Le Gland 2001), so that copies of one particle do not stay identical under a
    process noise far smaller than the estimation error. The draws are taken here, offsets
    first, then the jitter's normals; ``engine`` "compiled" runs the loop of
    :func:`._pf_kernel.resample_sets`, "numpy" the stacked form (one ``searchsorted`` over
    all sets, each set's cumulative weights shifted by its index), kept as the reference.
    """
    m, n, dim = x.shape
    offsets = rng.random((m,))
    h = roughening * (4.0 / (n * (dim + 2))) ** (1.0 / (dim + 4)) if roughening > 0 else 0.0
    normals = rng.standard_normal(x.shape) if roughening > 0 else np.zeros((0, 0, 0))
    if engine == "compiled":
        from ._pf_kernel import resample_sets  # Numba on first use (GridKalmanFilters)

        return np.asarray(resample_sets(logw, np.ascontiguousarray(x), offsets, normals, h))
    w = np.exp(logw)
    cdf = np.cumsum(w, axis=1)
    cdf[:, -1] = 1.0
    shift = np.arange(m)[:, None]
    pos = (offsets[:, None] + np.arange(n)) / n
    flat = np.searchsorted((cdf + shift).ravel(), (pos + shift).ravel())
    pick = np.minimum(flat.reshape(m, n) - shift * n, n - 1)
    out = np.take_along_axis(x, pick[..., None], axis=1)
    if roughening > 0:
        dev = x - np.einsum("mn,mni->mi", w, x)[:, None, :]
        cov = np.matmul((w[..., None] * dev).transpose(0, 2, 1), dev)
        diag = np.diagonal(cov, 0, 1, 2)
        chol = np.linalg.cholesky(cov + (diag * 1e-9 + 1e-30)[:, :, None] * np.eye(dim))
        out = out + h * np.matmul(normals, chol.transpose(0, 2, 1))
    return np.asarray(out)


class GridParticleFilters:
    """L x n particle filters (module docstring); parameters as GridKalmanFilters, plus
    ``n_particles`` per filter and ship and a ``seed``."""

    def __init__(
        self,
        parameters: Sequence[ShipParameters],
        n_ships: int,
        q: Array,
        r: Array,
        ts: float,
        *,
        n_particles: int = 1000,
        p0_velocity: float = 4.0,
        seed: int = 0,
        roughening: float = 1.0,
    ) -> None:
        self.n_filters, self.n_ships, self.n_particles = len(parameters), n_ships, n_particles
        self.q_chol = np.linalg.cholesky(np.asarray(q, float) + 1e-18 * np.eye(6))
        self.r = np.asarray(r, float)
        self.r_inv = np.linalg.inv(self.r)
        self.r_chol = np.linalg.cholesky(self.r)
        self.ts = float(ts)
        self.rng = np.random.default_rng(seed)
        self.roughening = roughening
        self.p0_velocity = p0_velocity
        self.m_inv = np.zeros((self.n_filters, 3, 3))
        self.d = np.zeros((self.n_filters, 3, 3))
        for l, p in enumerate(parameters):
            self.set_parameters(l, p)
        shape = (self.n_filters, n_ships)
        self.particles = np.zeros((*shape, n_particles, 6))
        self.logw = np.full((*shape, n_particles), -np.log(n_particles))
        self.tracked = np.zeros(shape, bool)
        self.age = np.zeros(shape, np.int64)
        self.resamples = 0

    def set_parameters(self, l: int, params: ShipParameters) -> None:
        """Replace filter ``l``'s model (fault injection or repair)."""
        self.m_inv[l], self.d[l] = params.model_matrices()

    # ---------------------------------------------------------------- pieces
    def _moments(self, idx: tuple[npt.NDArray[np.intp], ...]) -> tuple[Array, Array]:
        """Weighted pose mean (m, 3) and covariance (m, 3, 3) of the tracks ``idx``."""
        w = np.exp(self.logw[idx])  # (m, N)
        pose = self.particles[idx][..., :3]  # (m, N, 3)
        mean = np.einsum("mn,mni->mi", w, pose)
        mean[:, 2] = np.angle(np.einsum("mn,mn->m", w, np.exp(1j * pose[..., 2])))
        dev = pose - mean[:, None, :]
        dev[..., 2] = wrap_angle(dev[..., 2])
        cov = np.matmul((w[..., None] * dev).transpose(0, 2, 1), dev)
        return mean, cov

    def _resample(self, idx: tuple[npt.NDArray[np.intp], ...]) -> None:
        """Systematic resampling and regularisation of the tracks ``idx`` (all at once)."""
        self.particles[idx] = resample(
            self.logw[idx], self.particles[idx], self.rng, self.roughening
        )
        self.logw[idx] = -np.log(self.n_particles)
        self.resamples += idx[0].size

    # ---------------------------------------------------------------- the step
    def step(self, z: Array, u: Array, coverage: npt.NDArray[np.bool_]) -> FilterOutput:
        """Measurement update with z (L, n, 3), then time update with u (n, 3)."""
        stop = self.tracked & ~coverage
        self.tracked &= ~stop
        start = coverage & ~self.tracked
        old = self.tracked.copy()
        shape = (self.n_filters, self.n_ships)
        y_pred = np.zeros((*shape, 3))
        eps = np.zeros((*shape, 3))
        s = np.broadcast_to(self.r, (*shape, 3, 3)).copy()
        idx = np.nonzero(old)
        if idx[0].size:
            mean, cov = self._moments(idx)
            y_pred[idx] = mean
            e = z[idx] - mean
            e[:, 2] = wrap_angle(e[:, 2])
            eps[idx] = e
            s[idx] = cov + self.r
            d = z[idx][:, None, :] - self.particles[idx][..., :3]
            d[..., 2] = wrap_angle(d[..., 2])
            logw = self.logw[idx] - 0.5 * np.sum((d @ self.r_inv) * d, axis=-1)
            top = logw.max(axis=1, keepdims=True)
            w = np.exp(logw - top)
            tot = w.sum(axis=1, keepdims=True)
            self.logw[idx] = logw - top - np.log(tot)
            w /= tot
            low = 1.0 / np.sum(w * w, axis=1) < 0.5 * self.n_particles
            if low.any():
                self._resample((idx[0][low], idx[1][low]))
        out = FilterOutput(
            tracked=old, track_age=self.age.copy(), y_pred=y_pred, innovation=eps, innovation_cov=s
        )
        if start.any():
            si = np.nonzero(start)
            k = si[0].size
            init = np.zeros((k, self.n_particles, 6))
            init[..., :3] = (
                z[si][:, None, :]
                + self.rng.standard_normal((k, self.n_particles, 3)) @ self.r_chol.T
            )
            sd_v = np.sqrt([self.p0_velocity, self.p0_velocity, self.p0_velocity * 1e-4])
            init[..., 3:] = self.rng.standard_normal((k, self.n_particles, 3)) * sd_v
            self.particles[si] = init
            self.logw[si] = -np.log(self.n_particles)
            self.age[si] = 0
            self.tracked |= start
        from ._pf_kernel import predict_rows  # Numba on first use (GridKalmanFilters)

        for l in range(self.n_filters):  # one model per filter: L calls, not one per sample
            ships = np.nonzero(self.tracked[l])[0]
            if ships.size == 0:
                continue
            x = self.particles[l, ships]  # (m, N, 6)
            rows = x.reshape(-1, 6)
            u_rows = np.repeat(u[ships], self.n_particles, axis=0)  # each ship's input per particle
            normals = self.rng.standard_normal(rows.shape)
            self.particles[l, ships] = predict_rows(
                rows, u_rows, self.m_inv[l], self.d[l], self.ts, normals, self.q_chol
            ).reshape(x.shape)
        self.age[self.tracked] += 1
        return out
