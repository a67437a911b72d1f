"""Dynamic positioning of one ship with sensor fusion (Section 10.2.8.1): the chapter's test.

The ship (supply vessel by default) follows a reference under the feedback-linearising
controller of Eq. 10.18, which uses the *estimated* state and disturbance; the estimate comes
from the joint state-and-disturbance EKF or the particle filter
(:mod:`vessel_sim.filters.joint`) fusing position, heading and the coastal radar distance.
The disturbance is a constant earth-frame force (current and wind) plus random body-frame
forces. Pure computation: arrays in, arrays out.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from fdi_service.models.ship import SUPPLY_VESSEL, ShipParameters, rk4_step, rotation, wrap_angle

from .control.feedback_linearization import FeedbackLinearizingController
from .filters.joint import JointEKF, ParticleFilter
from .models.augmented import N_AUG, CoastalRadar
from .references import make_paths

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class PositioningConfig:
    """One positioning run (SI units, angles [rad])."""

    path: str = "circle"
    filter: Literal["ekf", "pf"] = "ekf"
    steps: int = 1500
    ts: float = 1.0
    seed: int = 0
    n_particles: int = 1000
    vessel: ShipParameters = SUPPLY_VESSEL
    radar: CoastalRadar = field(default_factory=CoastalRadar)
    disturbance: tuple[float, float, float] = (3.0e4, -2.0e4, 1.0e6)
    force_noise: tuple[float, float, float] = (4.0e3, 4.0e3, 2.0e5)
    sigma: tuple[float, float, float, float] = (1.0, 1.0, float(np.deg2rad(0.2)), 1.0)
    controller_omega: float = 0.05
    size: float = 400.0

    def measurement_noise(self) -> Array:
        return np.diag(np.square(self.sigma))

    def process_noise(self) -> Array:
        """Q (12, 12): random force as piecewise-constant acceleration; slow disturbance."""
        p, t = self.vessel, self.ts
        acc = np.array(self.force_noise) / np.array([p.m11, p.m22, p.m33])
        acc[:2] = acc[:2].max()
        q = np.zeros((N_AUG, N_AUG))
        for i in range(3):
            a2 = acc[i] ** 2
            q[i, i] = a2 * t**4 / 4
            q[i, 6 + i] = q[6 + i, i] = a2 * t**3 / 2
            q[6 + i, 6 + i] = a2 * t**2
            # the disturbance drifts: a random walk of its rate, 0.1 % of its scale per step
            dq = (1e-3 * max(abs(self.disturbance[i]), self.force_noise[i])) ** 2
            q[3 + i, 3 + i] = dq
            q[9 + i, 9 + i] = dq * 1e-2
        return q


@dataclass(frozen=True)
class PositioningResult:
    """Time series of a run: truth, reference, estimates, inputs, and the filter's cost."""

    t: Array  # (K,) [s]
    eta: Array  # (K, 3) true pose [m, m, rad]
    eta_ref: Array  # (K, 3)
    eta_hat: Array  # (K, 3) estimate before the measurement update (the controller's)
    nu_hat_err: Array  # (K, 3) error of the estimated earth-frame velocity [m/s, m/s, rad/s]
    d: Array  # (K, 3) true disturbance [N, N, N m]
    d_hat: Array  # (K, 3)
    tau: Array  # (K, 3) commanded earth-frame force [N, N, N m]
    cycle_s: float  # mean wall time of one filter cycle (update + predict) [s]

    def estimation_error(self) -> Array:
        e = self.eta_hat - self.eta
        e[:, 2] = wrap_angle(e[:, 2])
        return e

    def tracking_error(self) -> Array:
        e = self.eta - self.eta_ref
        e[:, 2] = wrap_angle(e[:, 2])
        return e


def simulate(cfg: PositioningConfig) -> PositioningResult:
    """Run one ship through ``cfg.steps`` samples (module docstring)."""
    rng = np.random.default_rng(cfg.seed)
    p = cfg.vessel
    m_inv, d_mat = p.model_matrices()
    ctrl = FeedbackLinearizingController.critically_damped(
        p.mass_matrix(), d_mat, cfg.controller_omega
    )
    paths = make_paths(cfg.path, 1, centre=(0.0, 0.0), size=cfg.size, speed=(1.2, 1.2), rng=rng)
    eta0, eta0_dot, _ = paths.pose(0.0)
    x = np.concatenate([eta0[0], eta0_dot[0]])
    dist = np.array(cfg.disturbance)
    r = cfg.measurement_noise()
    r_chol = np.linalg.cholesky(r)
    x0 = np.zeros(N_AUG)
    x0[0:3], x0[6:9] = x[0:3], x[3:6]
    p0 = np.diag(
        np.r_[
            np.square(cfg.sigma[:3]),
            np.square(np.abs(dist) + cfg.force_noise),
            [0.25, 0.25, 1e-4],
            np.square(1e-2 * (np.abs(dist) + cfg.force_noise)),
        ]
    )
    q = cfg.process_noise()
    # one ship: the EKF is stacked over ships (n = 1), the PF is a single filter
    if cfg.filter == "ekf":
        ekf = JointEKF(p, q, r, cfg.ts, cfg.radar, x0[None], p0)

        def estimate() -> Array:
            return np.asarray(ekf.x[0])

        def update(z: Array) -> None:
            ekf.update(z[None])

        def predict(u: Array) -> None:
            ekf.predict(u[None])

    else:
        pf = ParticleFilter(p, q, r, cfg.ts, cfg.radar, x0, p0, cfg.n_particles, seed=cfg.seed)
        estimate, update, predict = pf.estimate, pf.update, pf.predict
    k_n = cfg.steps
    out = {k: np.zeros((k_n, 3)) for k in ("eta", "ref", "hat", "nu", "d", "dh", "tau")}
    cycle = 0.0
    for k in range(k_n):
        t = k * cfg.ts
        z = cfg.radar.measure(x) + r_chol @ rng.standard_normal(4)
        z[2] = wrap_angle(z[2])
        c0 = time.perf_counter()
        est = estimate()
        out["hat"][k], out["nu"][k] = est[0:3], est[6:9] - x[3:6]
        update(z)
        est = estimate()
        cycle += time.perf_counter() - c0
        eta_d, eta_d_dot, eta_d_ddot = paths.pose(t)
        x_hat = np.concatenate([est[0:3], est[6:9]])[None]
        tau = ctrl.earth_force(x_hat, eta_d, eta_d_dot, eta_d_ddot, est[3:6][None])[0]
        out["eta"][k], out["ref"][k], out["d"][k], out["dh"][k], out["tau"][k] = (
            x[0:3],
            eta_d[0],
            dist,
            est[3:6],
            tau,
        )
        c0 = time.perf_counter()
        predict(tau)
        cycle += time.perf_counter() - c0
        w = rotation(x[2]) @ (np.array(cfg.force_noise) * rng.standard_normal(3))
        for _ in range(4):
            x, _j = rk4_step(x, tau + dist + w, m_inv, d_mat, cfg.ts / 4)
    return PositioningResult(
        t=np.arange(k_n, dtype=float) * cfg.ts,
        eta=out["eta"],
        eta_ref=out["ref"],
        eta_hat=out["hat"],
        nu_hat_err=out["nu"],
        d=out["d"],
        d_hat=out["dh"],
        tau=out["tau"],
        cycle_s=cycle / k_n,
    )
