"""The local filters of the grid: the state-dependent KF of Eqs. 10.161-10.162, EKF covariance.

One filter per grid cell; each tracks every ship inside its coverage. All filters and ships
are stepped together as stacked arrays (shape (L, n, ...)), with solves instead of inverses.

Contract, per step k, for each tracked ship:

- ``y_pred = C x(k|k-1)`` with C = [I 0], the innovation ``eps = z(k) - y_pred`` (heading
  wrapped), its covariance ``S = C P(k|k-1) C^T + R``;
- measurement update ``x(k|k) = x(k|k-1) + K eps``, ``K = P C^T S^-1``, Joseph-form P;
- time update with the earth-frame input u*(k): the filter's *own* ship model (Eq. 10.162,
  integrated by RK4 over Ts, which propagates with the yaw rate along the interval rather than
  freezing it, docs/corrections.md)
  and P(k+1|k) = F P F^T + Q with F the exact Jacobian of that step.

A new track starts at the first measurement inside the coverage (position and heading from
the measurement, zero velocity, large velocity variance); ``track_age`` counts steps since.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from .hinf_kf import HInfinityFilterError
from .ship import ShipParameters, rk4_step, wrap_angle
from .usv import usv_rk4_step

Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@dataclass(frozen=True)
class FilterOutput:
    """What the filters produced this step: arrays over (L, n); valid where ``tracked``."""

    tracked: BoolArray
    track_age: npt.NDArray[np.int64]
    y_pred: Array
    innovation: Array
    innovation_cov: Array


class GridKalmanFilters:
    """L state-dependent Kalman filters, each with its own model parameters, over n ships.

    Parameters
    ----------
    parameters : sequence of ShipParameters
        One model per filter (the nominal ship unless a fault is injected).
    n_ships : int
    q : (6, 6) array
        Process noise covariance per step [m^2, rad^2, m^2/s^2, rad^2/s^2].
    r : (3, 3) array
        Measurement noise covariance [m^2, m^2, rad^2].
    ts : float
        Sampling period [s].
    p0_velocity : float
        Initial velocity variance of a new track [m^2/s^2].
    engine : {"compiled", "numpy"}
        ``compiled`` (default): one Numba loop over the (filter, ship) slots
        (:mod:`fdi_service.models._ekf_kernel`, ~1 M updates/s on one core); ``numpy``: the
        stacked-array form below, kept as the reference the tests compare the kernel with.
    model : {"ship", "usv"}
        ``ship`` (default): the 3-DOF ship of Eqs. 10.12-10.17, state [eta, eta_dot], input
        the earth-frame force; ``usv``: the underactuated vessel of Eq. 10.119 (hovercraft or
        H-infinity-controlled USV), state [x, y, psi, u, v, r], input [tau_u, 0, tau_r] (body
        accelerations [m/s^2, -, rad/s^2]), its parameter beta = d22 / m22 of
        :func:`fdi_service.models.usv.usv_parameters`; numpy engine only.
    theta : float
        0 (default): Kalman filters; > 0: H-infinity Kalman filters (Eqs. 10.158-10.159,
        :mod:`fdi_service.models.hinf_kf`, W = I) with robustness level theta, numpy engine
        only; what they publish is the same (S = C P^- C^T + R).
    """

    def __init__(
        self,
        parameters: Sequence[ShipParameters],
        n_ships: int,
        q: Array,
        r: Array,
        ts: float,
        *,
        p0_velocity: float = 4.0,
        engine: Literal["compiled", "numpy"] = "compiled",
        model: Literal["ship", "usv"] = "ship",
        theta: float = 0.0,
    ) -> None:
        if engine not in ("compiled", "numpy"):
            raise ValueError(f"engine must be 'compiled' or 'numpy', not {engine!r}")
        if model not in ("ship", "usv"):
            raise ValueError(f"model must be 'ship' or 'usv', not {model!r}")
        if model == "usv" and engine == "compiled":
            raise ValueError("the compiled kernel runs the ship model; model='usv' needs numpy")
        if theta < 0 or (theta > 0 and engine == "compiled"):
            raise ValueError(f"theta >= 0, and theta > 0 needs engine='numpy' (got {theta})")
        self.engine, self.model, self.theta = engine, model, float(theta)
        self.n_filters = len(parameters)
        self.n_ships = n_ships
        self.q = np.asarray(q, float)
        self.r = np.asarray(r, float)
        #: per filter, the factors its Q and R are run with (a mistuned filter: set_noise)
        self.q_scale = np.ones(self.n_filters)
        self.r_scale = np.ones(self.n_filters)
        self.ts = float(ts)
        self.m_inv = np.zeros((self.n_filters, 3, 3))
        self.d = np.zeros((self.n_filters, 3, 3))
        self.beta = np.zeros(self.n_filters)
        for l, p in enumerate(parameters):
            self.set_parameters(l, p)
        shape = (self.n_filters, n_ships)
        self.x = np.zeros((*shape, 6))
        self.p = np.zeros((*shape, 6, 6))
        self.tracked = np.zeros(shape, bool)
        self.age = np.zeros(shape, np.int64)
        self._p0 = np.zeros((6, 6))
        self._p0[:3, :3] = self.r
        self._p0[3:5, 3:5] = np.eye(2) * p0_velocity
        self._p0[5, 5] = p0_velocity * 1e-4

    def resize(self, n_ships: int) -> None:
        """Room for ``n_ships`` ships (existing tracks keep their slots)."""
        extra = n_ships - self.n_ships
        if extra <= 0:
            return
        nl = self.n_filters
        self.x = np.concatenate([self.x, np.zeros((nl, extra, 6))], axis=1)
        self.p = np.concatenate([self.p, np.zeros((nl, extra, 6, 6))], axis=1)
        self.tracked = np.concatenate([self.tracked, np.zeros((nl, extra), bool)], axis=1)
        self.age = np.concatenate([self.age, np.zeros((nl, extra), np.int64)], axis=1)
        self.n_ships = n_ships

    def fork(self, l: int, parameters: Sequence[ShipParameters]) -> GridKalmanFilters:
        """New filters, one per model in ``parameters``, each starting from filter ``l``'s state.

        What-if copies of one local filter (the detection benchmark runs every fault variant
        of the faulty filter on the same measurements).
        """
        out = GridKalmanFilters(
            parameters,
            self.n_ships,
            self.q,
            self.r,
            self.ts,
            engine=self.engine,
            model=self.model,
            theta=self.theta,
        )
        out._p0 = self._p0.copy()
        out.q_scale[:], out.r_scale[:] = self.q_scale[l], self.r_scale[l]
        out.x[:] = self.x[l]
        out.p[:] = self.p[l]
        out.tracked[:] = self.tracked[l]
        out.age[:] = self.age[l]
        return out

    def set_parameters(self, l: int, params: ShipParameters) -> None:
        """Replace filter ``l``'s model (fault injection or repair)."""
        self.m_inv[l], self.d[l] = params.model_matrices()
        self.beta[l] = params.d22 / params.m22

    def set_noise(self, l: int, q_scale: float = 1.0, r_scale: float = 1.0) -> None:
        """Run filter ``l`` with ``q_scale`` Q and ``r_scale`` R (a mistuned filter, or its
        repair with 1, 1); a new track's initial covariance stays the nominal one."""
        if not (q_scale > 0 and r_scale > 0):
            raise ValueError(f"noise factors must be > 0, got Q x{q_scale}, R x{r_scale}")
        self.q_scale[l], self.r_scale[l] = q_scale, r_scale

    def step(self, z: Array, u: Array, coverage: BoolArray) -> FilterOutput:
        """Measurement update with z (L, n, 3), then time update with u (n, 3).

        Returns the outputs of the measurement update for the ships tracked before it.
        """
        if self.engine == "compiled":
            return self._step_compiled(z, u, coverage)
        stop = self.tracked & ~coverage
        self.tracked &= ~stop
        start = coverage & ~self.tracked
        old = self.tracked.copy()

        y_pred = self.x[..., :3].copy()
        r = self.r_scale[:, None, None, None] * self.r  # (L, 1, 3, 3)
        s = self.p[..., :3, :3] + r
        eps = z - y_pred
        eps[..., 2] = wrap_angle(eps[..., 2])
        out = FilterOutput(
            tracked=old,
            track_age=self.age.copy(),
            y_pred=y_pred,
            innovation=eps,
            innovation_cov=s,
        )

        idx = np.nonzero(old)
        if idx[0].size and self.theta > 0:
            self._hinf_update(idx, eps[idx])
        elif idx[0].size:
            p = self.p[idx]
            kt = np.linalg.solve(s[idx], p[:, :3, :])  # K^T, (m, 3, 6)
            k = np.swapaxes(kt, 1, 2)
            self.x[idx] = self.x[idx] + np.einsum("mij,mj->mi", k, eps[idx])
            ikc = np.broadcast_to(np.eye(6), p.shape).copy()
            ikc[:, :, :3] -= k
            self.p[idx] = ikc @ p @ np.swapaxes(ikc, 1, 2) + k @ r[idx[0], 0] @ kt
        if start.any():
            si = np.nonzero(start)
            self.x[si] = 0.0
            self.x[si[0], si[1], :3] = z[si]
            self.p[si] = self._p0
            self.age[si] = 0
            self.tracked |= start

        act = np.nonzero(self.tracked)
        if act[0].size:
            if self.model == "usv":
                xn, f = usv_rk4_step(self.x[act], u[act[1]][:, [0, 2]], self.beta[act[0]], self.ts)
            else:
                xn, f_ship = rk4_step(
                    self.x[act],
                    u[act[1]],
                    self.m_inv[act[0]],
                    self.d[act[0]],
                    self.ts,
                    with_jacobian=True,
                )
                assert f_ship is not None
                f = f_ship
            self.x[act] = xn
            q = self.q_scale[act[0], None, None] * self.q
            self.p[act] = f @ self.p[act] @ np.swapaxes(f, 1, 2) + q
            self.age[act] += 1
        return out

    def step_slots(self, slots: npt.NDArray[np.intp], z: Array, u: Array) -> FilterOutput:
        """:meth:`step` with every filter measuring the ships in ``slots`` alike: z (n, 3),
        u (n, 3); the other slots' tracks end (twins of one filter fed with its batch)."""
        nt, cap = self.n_filters, self.n_ships
        zz = np.zeros((nt, cap, 3))
        zz[:, slots] = z
        uu = np.zeros((cap, 3))
        uu[slots] = u
        cover = np.zeros((nt, cap), bool)
        cover[:, slots] = True
        return self.step(zz, uu, cover)

    def _hinf_update(self, idx: tuple[npt.NDArray[np.intp], ...], eps: Array) -> None:
        """The H-infinity measurement update (Eq. 10.158, W = I) of the tracks ``idx``.

        D = [I - theta P + C^T R^-1 C P]^-1, K = P D C^T R^-1, x += K eps, and P D in place
        of the posterior covariance, so that the time update gives Eq. 10.159's F P D F^T + Q
        (theta = 0: the Kalman filter's posterior (P^-1 + C^T R^-1 C)^-1). Checks
        P^-1 - theta I + C^T R^-1 C > 0 for every track (HInfinityFilterError otherwise).
        """
        p = self.p[idx]
        ctrc = np.zeros((idx[0].size, 6, 6))
        ctrc[:, :3, :3] = np.linalg.inv(self.r)[None] / self.r_scale[idx[0], None, None]
        info = np.linalg.inv(p) - self.theta * np.eye(6) + ctrc
        low = np.linalg.eigvalsh(0.5 * (info + np.swapaxes(info, 1, 2))).min(axis=1)
        if np.any(low <= 0):
            bad = int(np.argmin(low))
            raise HInfinityFilterError(
                f"filter {idx[0][bad]}, ship {idx[1][bad]}: P^-1 - theta I + C^T R^-1 C is not "
                f"positive definite (theta = {self.theta:g} too large)"
            )
        m = np.eye(6) - self.theta * p + ctrc @ p
        pd = np.swapaxes(np.linalg.solve(np.swapaxes(m, 1, 2), np.swapaxes(p, 1, 2)), 1, 2)
        pd = 0.5 * (pd + np.swapaxes(pd, 1, 2))  # P D, symmetric in exact arithmetic
        k = pd[:, :, :3] @ ctrc[:, :3, :3]
        self.x[idx] = self.x[idx] + np.einsum("mij,mj->mi", k, eps)
        self.p[idx] = pd

    def _step_compiled(self, z: Array, u: Array, coverage: BoolArray) -> FilterOutput:
        """:meth:`step` by the compiled kernel (same formulas, one slot at a time).

        Numba is imported here, on the first compiled step, not with the module: the
        service imports this class for its twins (``--physical`` only), and Numba with
        LLVM adds ~65 MB to the resident set of a process that never steps a bank.
        """
        from ._ekf_kernel import ekf_bank_step

        shape = (self.n_filters, self.n_ships)
        out = FilterOutput(
            tracked=np.empty(shape, bool),
            track_age=np.empty(shape, np.int64),
            y_pred=np.empty((*shape, 3)),
            innovation=np.empty((*shape, 3)),
            innovation_cov=np.empty((*shape, 3, 3)),
        )
        ekf_bank_step(
            self.x,
            self.p,
            self.tracked,
            self.age,
            self.m_inv,
            self.d,
            self.q,
            self.r,
            self.q_scale,
            self.r_scale,
            self._p0,
            np.ascontiguousarray(z, float),
            np.ascontiguousarray(u, float),
            np.ascontiguousarray(coverage, bool),
            self.ts,
            out.tracked,
            out.track_age,
            out.y_pred,
            out.innovation,
            out.innovation_cov,
        )
        return out
