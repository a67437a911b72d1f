"""Estimation-based nonlinear H-infinity tracking of the USV (Section 10.4.6): Table 10.3's test.

Only the position (x, y) is measured; the H-infinity Kalman filter (10.158-10.159) estimates
the rest, its time update the model's RK4 step with A_d, B_d from the exponential of the
linearisation; the controller (vessel_sim.control.hinf) uses the estimate. Pure computation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import linalg

from fdi_service.models.hinf_kf import HInfinityKalmanFilter
from fdi_service.models.usv import flat_reference, usv_jacobians, usv_rk4

from .control.hinf import HInfinityController
from .references import FlatPath

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class TrackedRun:
    """States and their references of a run, (K, 6) each."""

    x: Array
    x_ref: Array

    def rmse(self, start: int = 0) -> Array:
        """Per-state RMSE after ``start`` samples, heading error wrapped (6,)."""
        e = self.x[start:] - self.x_ref[start:]
        e[:, 2] = np.angle(np.exp(1j * e[:, 2]))
        return np.asarray(np.sqrt(np.mean(e * e, axis=0)))


@dataclass(frozen=True)
class UsvRun(TrackedRun):
    """An H-infinity run: states, references, estimates, inputs, rho used."""

    x_hat: Array  # (K, 6)
    tau: Array  # (K, 2)
    rho: Array  # (K,)


def simulate_usv(
    path: FlatPath,
    *,
    beta: float = 15.0,
    rho: float = 5.0,
    theta: float = 0.1,
    steps: int = 1500,
    dt: float = 0.1,
    sigma: float = 0.01,
    seed: int = 0,
) -> UsvRun:
    """Run the USV along ``path`` for ``steps`` samples of ``dt`` [s] (module docstring)."""
    rng = np.random.default_rng(seed)
    ctrl = HInfinityController(beta=beta, rho=rho)
    c = np.zeros((2, 6))
    c[0, 0] = c[1, 1] = 1.0
    r, q = np.eye(2) * sigma**2, np.eye(6) * 1e-6

    def ref(t: float) -> Array:
        p, dp, ddp, dddp = path.derivatives(t, 3)
        return flat_reference(p, dp, ddp, dddp, beta)

    x = ref(0.0)
    f = HInfinityKalmanFilter(x + np.r_[0.05, -0.05, 0, 0, 0, 0], np.eye(6) * 1e-2, theta)
    out = {k: np.zeros((steps, n)) for k, n in (("x", 6), ("r", 6), ("h", 6), ("u", 2))}
    rhos = np.zeros(steps)
    for k in range(steps):
        f.update(x[:2] + sigma * rng.standard_normal(2), c, r)
        xr = ref(k * dt)
        u = ctrl.control(f.x, xr)
        out["x"][k], out["r"][k], out["h"][k], out["u"][k] = x, xr, f.x, u
        rhos[k] = ctrl.rho_used
        a, b = usv_jacobians(f.x, beta)
        big = np.zeros((8, 8))
        big[:6, :6], big[:6, 6:] = a, b
        e = linalg.expm(big * dt)
        f.predict(e[:6, :6], e[:6, 6:], u, q, step=lambda s, v: usv_rk4(s, v, beta, dt))
        for _ in range(5):
            x = usv_rk4(x, u, beta, dt / 5)
    return UsvRun(out["x"], out["r"], out["h"], out["u"], rhos)


@dataclass(frozen=True)
class FlatRun(TrackedRun):
    """A flatness-controlled hovercraft run: states, references, inputs, disturbances."""

    tau: Array  # (K, 2)
    d_flat: Array  # (K, 2) the true disturbance seen on x^(4), y^(4) [m/s^4]
    d_hat: Array  # (K, 2) its DFNKF estimate


def simulate_flat(
    path: FlatPath,
    *,
    beta: float = 15.0,
    steps: int = 15000,
    dt: float = 0.01,
    sigma: float = 0.002,
    yaw_disturbance: float = 0.05,
    disturbance_noise: tuple[float, float] = (1e-3, 1e-1),
    compensate: bool = True,
    seed: int = 0,
) -> FlatRun:
    """Flatness-based control with DFNKF disturbance compensation (Section 10.3).

    A yaw-moment disturbance ``yaw_disturbance`` sin(0.2 t) [rad/s^2] acts on the vessel;
    positions are measured with noise ``sigma`` [m]. ``disturbance_noise``: the process noise
    per step of the disturbance states and of their rates in the DFNKF; ``compensate``:
    whether the controller subtracts the DFNKF's estimate.
    """
    from .control.flatness import FlatnessController, fourth_derivative_map, output_derivatives
    from .filters.dfnkf import N_DF, DerivativeFreeKF

    rng = np.random.default_rng(seed)
    ctrl = FlatnessController(beta=beta, lam=0.5)
    p, dp, ddp, dddp = path.derivatives(0.0, 3)
    x = flat_reference(p, dp, ddp, dddp, beta)
    ctrl.start(x, dp, ddp)
    d1, d2, d3 = output_derivatives(np.r_[x, ctrl.z], beta)
    z0 = np.zeros(N_DF)
    z0[[0, 1, 2, 3]] = [x[0], d1[0], d2[0], d3[0]]
    z0[[4, 5, 6, 7]] = [x[1], d1[1], d2[1], d3[1]]
    qd, qd2 = disturbance_noise
    q = np.diag([1e-10] * 8 + [qd, qd2, qd, qd2])
    obs = DerivativeFreeKF(dt, q, np.eye(2) * sigma**2, z0, np.eye(N_DF) * 1e-6)
    out = {k: np.zeros((steps, n)) for k, n in (("x", 6), ("r", 6), ("u", 2), ("d", 2), ("h", 2))}
    for k in range(steps):
        t = k * dt
        obs.update(x[:2] + sigma * rng.standard_normal(2))
        ref = path.derivatives(t, 4)
        d_hat = obs.disturbance if compensate else None
        u = ctrl.control(x, (ref[0], ref[1], ref[2], ref[3], ref[4]), dt, d_hat)
        obs.predict(ctrl.nu_applied)
        d_yaw = yaw_disturbance * np.sin(0.2 * t)
        _f, m = fourth_derivative_map(np.r_[x, ctrl.z], beta)
        out["x"][k] = x
        out["r"][k] = flat_reference(ref[0], ref[1], ref[2], ref[3], beta)
        out["u"][k], out["d"][k], out["h"][k] = u, m[:, 1] * d_yaw, obs.disturbance
        x = usv_rk4(x, u + np.array([0.0, d_yaw]), beta, dt)
    return FlatRun(out["x"], out["r"], out["u"], out["d"], out["h"])
