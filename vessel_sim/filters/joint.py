"""Sensor fusion for the ship: the joint state-and-disturbance EKF and the particle filter.

Both estimate the 12-state model of :mod:`vessel_sim.models.augmented` (Eqs. 10.21-10.23:
pose, disturbance force, their rates) from z = [x, y, psi, d1] -- position, heading and the
coastal radar's distance to a reference plane (Eqs. 10.24-10.28) -- and are stacked over
ships (EKF) or particles (PF).

EKF (Section 10.2.6): measurement update with the Jacobian of gamma (10.28, corrected) and a
Joseph-form covariance; time update by RK4 over Ts with the exact Jacobian of the step.

PF (Section 10.2.7, Eqs. 10.29-10.38): particles propagated through the same RK4 step plus
process noise drawn from Q; weights w_k^i proportional to w_{k-1}^i p(z_k | xi^i)
(docs/corrections.md: the chapter's 10.36-10.37 carry typos) kept as logarithms, so that a
sharp likelihood does not underflow; systematic resampling (one uniform draw, N equally spaced
positions on the cumulative weights) when the effective sample size drops below half the
particles, followed by a regularisation jitter shaped by the particles' covariance: the ship's
process noise is far smaller than the estimation error, and without it the resampled copies
collapse onto a few states and the filter diverges (measured: position errors of km within 1500
steps). With bandwidth 0.7 x Silverman's the position error stayed at 0.32-0.40 m over six
seeds (EKF: 0.2-0.25 m; 0.5 x diverged in 2 of 6, 0.25 x in 6 of 6). The chapter averages a
position weight and a radar weight; the product used here is the likelihood of the joint
measurement, which is what Bayes' rule asks for. The cycle of the 6-state model runs compiled,
one pass over the particles each for the weights, the resampling and the time update
(:mod:`._pf_kernel`); the 12-state model's time update stays one stacked RK4 call."""

from __future__ import annotations

from typing import Literal

import numpy as np
import numpy.typing as npt

from fdi_service.models.ship import ShipParameters, rk4_step, wrap_angle

from ..models.augmented import N_AUG, CoastalRadar, augmented_rk4
from .grid_pf import resample

Array = npt.NDArray[np.float64]


def _innovation(z: Array, zhat: Array) -> Array:
    e = z - zhat
    e[..., 2] = wrap_angle(e[..., 2])
    return e


class JointEKF:
    """The EKF of Section 10.2.6 on the 12-state model, for ``n`` ships at once.

    Parameters
    ----------
    params : ShipParameters
        The filter's model.
    q : (12, 12) array
        Process noise per step (the disturbance enters through its rate) [SI].
    r : (4, 4) array
        Measurement noise [m^2, m^2, rad^2, m^2].
    ts : float
        Sampling period [s].
    radar : CoastalRadar
    x0 : (n, 12) array
        Initial estimates; ``p0`` (12, 12) their covariance.
    """

    def __init__(
        self,
        params: ShipParameters,
        q: Array,
        r: Array,
        ts: float,
        radar: CoastalRadar,
        x0: Array,
        p0: Array,
    ) -> None:
        self.m_inv, self.d = params.model_matrices()
        self.q, self.r, self.ts, self.radar = np.asarray(q), np.asarray(r), float(ts), radar
        self.x = np.array(x0, float)
        self.p = np.broadcast_to(np.asarray(p0, float), (*self.x.shape[:-1], N_AUG, N_AUG)).copy()

    def update(self, z: Array) -> Array:
        """Measurement update with z (n, 4); returns the innovations (n, 4)."""
        h = self.radar.jacobian(self.x)
        e = _innovation(z, self.radar.measure(self.x))
        s = h @ self.p @ np.swapaxes(h, -1, -2) + self.r
        kt = np.linalg.solve(s, h @ self.p)  # K^T
        k = np.swapaxes(kt, -1, -2)
        self.x = self.x + np.einsum("...ij,...j->...i", k, e)
        ikh = np.eye(N_AUG) - k @ h
        self.p = ikh @ self.p @ np.swapaxes(ikh, -1, -2) + k @ self.r @ kt
        return e

    def predict(self, u: Array) -> None:
        """Time update with the earth-frame input u (n, 3) [N, N, N m]."""
        self.x, f = augmented_rk4(self.x, u, self.m_inv, self.d, self.ts, with_jacobian=True)
        assert f is not None
        self.p = f @ self.p @ np.swapaxes(f, -1, -2) + self.q


class ParticleFilter:
    """The particle filter of Section 10.2.7 for one ship, ``n_particles`` at once.

    ``states`` selects the model: 12 (pose, disturbance and rates, Eq. 10.22) or 6 (pose and
    rate only, the disturbance left to the process noise). ``engine`` "compiled" runs the
    cycle through :mod:`._pf_kernel`, "numpy" in stacked numpy (the tested reference; the
    same draws in the same order, so both give the same particles to rounding).
    """

    def __init__(
        self,
        params: ShipParameters,
        q: Array,
        r: Array,
        ts: float,
        radar: CoastalRadar,
        x0: Array,
        p0: Array,
        n_particles: int = 1000,
        *,
        seed: int = 0,
        resample_threshold: float = 0.5,
        roughening: float = 0.7,
        engine: Literal["compiled", "numpy"] = "compiled",
    ) -> None:
        if engine not in ("compiled", "numpy"):
            raise ValueError(f"engine is 'compiled' or 'numpy', not {engine!r}")
        self.engine = engine
        self.m_inv, self.d = params.model_matrices()
        self.ts, self.radar = float(ts), radar
        self.n_states = int(np.shape(x0)[-1])
        if self.n_states not in (6, N_AUG):
            raise ValueError(f"the particle filter runs the 6- or 12-state model, not {x0}")
        self.rng = np.random.default_rng(seed)
        self.q_chol = np.linalg.cholesky(np.asarray(q) + 1e-18 * np.eye(self.n_states))
        self.r_inv = np.linalg.inv(r)
        self._point = np.asarray(radar.point, float)
        self._plane = np.array(
            [radar.plane_distance, np.cos(radar.plane_angle), np.sin(radar.plane_angle)]
        )
        self.threshold = resample_threshold
        self.roughening = roughening
        chol0 = np.linalg.cholesky(p0)
        self.particles = (
            np.asarray(x0) + self.rng.standard_normal((n_particles, self.n_states)) @ chol0.T
        )
        self.logw = np.full(n_particles, -np.log(n_particles))
        self.resamples = 0

    @property
    def n(self) -> int:
        return int(self.particles.shape[0])

    def update(self, z: Array) -> None:
        """Measurement update (Eqs. 10.33-10.37) with z (4,): the log-weights, then a
        resampling if the effective size fell below the threshold (the compiled engine
        imports Numba on first use)."""
        if self.engine == "numpy":
            e = _innovation(np.broadcast_to(z, (self.n, 4)), self.radar.measure(self.particles))
            logw = self.logw - 0.5 * np.sum((e @ self.r_inv) * e, axis=1)
            top = logw.max()
            w = np.exp(logw - top)
            total = w.sum()
            self.logw = logw - (top + np.log(total))
            ess = total * total / float(w @ w)
        else:
            from ._pf_kernel import reweight

            ess = reweight(
                self.particles,
                np.asarray(z, float),
                self.r_inv,
                self._point,
                self._plane,
                self.logw,
            )
        if ess < self.threshold * self.n:
            self.resample()

    def effective_size(self) -> float:
        """1 / sum w^2 [particles]."""
        w = np.exp(self.logw)
        return float(1.0 / (w @ w))

    def resample(self) -> None:
        """Systematic resampling, then the regularisation jitter (grid_pf.resample)."""
        self.particles = resample(
            self.logw[None], self.particles[None], self.rng, self.roughening, self.engine
        )[0]
        self.logw = np.full(self.n, -np.log(self.n))
        self.resamples += 1

    def predict(self, u: Array) -> None:
        """Time update (Eq. 10.38): the model's step plus process noise; the 6-state model in
        one compiled pass (:func:`._pf_kernel.predict_rows`)."""
        u = np.asarray(u, float)
        normals = self.rng.standard_normal(self.particles.shape)
        if self.n_states == N_AUG or self.engine == "numpy":
            step = augmented_rk4 if self.n_states == N_AUG else rk4_step
            xp = step(self.particles, u, self.m_inv, self.d, self.ts)[0]
            self.particles = xp + normals @ self.q_chol.T
            return
        from ._pf_kernel import predict_rows

        ub = np.broadcast_to(u, (self.n, 3))
        self.particles = predict_rows(
            self.particles, ub, self.m_inv, self.d, self.ts, normals, self.q_chol
        )

    def estimate(self) -> Array:
        """Weighted mean, heading as a circular mean, shape (n_states,)."""
        w = np.exp(self.logw)
        m = w @ self.particles
        m[2] = np.angle(w @ np.exp(1j * self.particles[:, 2]))
        return np.asarray(m)
