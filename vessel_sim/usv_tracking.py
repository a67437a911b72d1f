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

from .control.hinf import HInfinityController
from .filters.hinf_kf import HInfinityKalmanFilter
from .models.usv import flat_reference, usv_jacobians, usv_rk4
from .references import FlatPath

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class UsvRun:
    """Time series of one run: states, references, estimates, inputs, rho used."""

    x: Array  # (K, 6)
    x_ref: Array  # (K, 6)
    x_hat: Array  # (K, 6)
    tau: Array  # (K, 2)
    rho: Array  # (K,)

    def rmse(self, start: int = 0) -> Array:
        """Per-state RMSE after ``start`` samples, heading error wrapped (6,)."""
        e = self.x[start:] - self.x_ref[start:]
        e[:, 2] = np.angle(np.exp(1j * e[:, 2]))
        return np.asarray(np.sqrt(np.mean(e * e, axis=0)))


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
