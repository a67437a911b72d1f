"""Kinematic trackers of surveillance practice, batched over (cell, ship) tracks.

The trackers an operator runs on AIS or radar plots carry no ship model and no input:

``cv``  nearly constant velocity (white-noise acceleration), state [x, y, vx, vy]
        [m, m, m/s, m/s]; per plane axis, over one cycle T,

        .. math::

            F = \\begin{bmatrix} 1 & T \\\\ 0 & 1 \\end{bmatrix},\\quad
            Q = q \\begin{bmatrix} T^3/3 & T^2/2 \\\\ T^2/2 & T \\end{bmatrix},

        q the white-acceleration intensity ``accel_psd`` [m^2/s^3] (Bar-Shalom, Li and
        Kirubarajan, *Estimation with Applications to Tracking*, 2001, Sec. 6.2.2).
``ct``  coordinated turn, state [x, y, s, chi, omega] (speed [m/s], course [rad] from the
        x axis, turn rate [rad/s]); exact integration over T at constant s and omega, Q from
        ``accel_psd`` (speed and position) and ``turn_psd`` [rad^2/s^3] (course and turn
        rate) in the same white-noise form; an extended KF (Jacobian by central
        differences).

Both measure x, y [m] and optionally the course over ground [rad] (``course``: atan2(vy, vx)
for ``cv``, chi for ``ct``). A cycle updates a track only where a report arrived
(``measured``); a predict-only cycle carries no innovation. Pure numpy: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .ship import wrap_angle

__all__ = ["KinematicStep", "KinematicTracker", "cv_matrices", "ct_noise"]

Array = npt.NDArray[np.float64]


def cv_matrices(ts: float, accel_psd: float) -> tuple[Array, Array]:
    """F (4, 4) and Q (4, 4) of the nearly-constant-velocity model over one cycle ``ts`` [s]."""
    f1 = np.array([[1.0, ts], [0.0, 1.0]])
    q1 = accel_psd * np.array([[ts**3 / 3, ts**2 / 2], [ts**2 / 2, ts]])
    perm = [0, 2, 1, 3]  # (x, vx, y, vy) -> (x, y, vx, vy)
    f = np.asarray(np.kron(np.eye(2), f1)[np.ix_(perm, perm)], dtype=np.float64)
    q = np.asarray(np.kron(np.eye(2), q1)[np.ix_(perm, perm)], dtype=np.float64)
    return f, q


def ct_noise(ts: float, accel_psd: float, turn_psd: float) -> Array:
    """Q (5, 5) of the coordinated-turn model over ``ts`` [s] (white-noise form per pair:
    position-speed driven by ``accel_psd``, course-turn rate by ``turn_psd``)."""
    q = np.zeros((5, 5))
    a = np.array([[ts**3 / 3, ts**2 / 2], [ts**2 / 2, ts]])
    q[0, 0] = q[1, 1] = accel_psd * ts**3 / 3
    q[2, 2] = accel_psd * ts
    q[np.ix_([3, 4], [3, 4])] = turn_psd * a
    return q


def _ct_step(x: Array, ts: float) -> Array:
    """The coordinated-turn transition of states x (..., 5) over ts [s]."""
    px, py, s, chi, om = (x[..., i] for i in range(5))
    small = np.abs(om) < 1e-9
    om_safe = np.where(small, 1.0, om)
    c2 = chi + om * ts
    dx = np.where(small, s * np.cos(chi) * ts, s / om_safe * (np.sin(c2) - np.sin(chi)))
    dy = np.where(small, s * np.sin(chi) * ts, s / om_safe * (np.cos(chi) - np.cos(c2)))
    return np.stack([px + dx, py + dy, s, c2, om], axis=-1)


def _jacobian(f: object, x: Array, ts: float) -> Array:
    """Central-difference Jacobian (..., n, n) of the transition ``f`` at x (..., n)."""
    n = x.shape[-1]
    jac = np.empty((*x.shape, n))
    for j in range(n):
        h = 1e-6 * np.maximum(np.abs(x[..., j]), 1.0)
        e = np.zeros(n)
        e[j] = 1.0
        hi = f(x + h[..., None] * e, ts)  # type: ignore[operator]
        lo = f(x - h[..., None] * e, ts)  # type: ignore[operator]
        jac[..., :, j] = (hi - lo) / (2 * h[..., None])
    return jac


@dataclass
class KinematicStep:
    """One cycle's output of the tracks that were active, shapes (m, c) and (m, c, c)."""

    y_pred: Array
    innovation: Array
    innovation_cov: Array
    z: Array


class KinematicTracker:
    """A bank of kinematic tracks (one per (cell, ship) pair), advanced one cycle at a time.

    Parameters
    ----------
    kind : {"cv", "ct"}
        The motion model (module docstring).
    ts : float
        The cycle T [s].
    q : (n, n) array
        Process-noise covariance per cycle (the descriptor's Q).
    r : (c, c) array
        Measurement-noise covariance (the descriptor's R) [m^2, rad^2].
    course : bool
        Whether the course over ground is measured (third output).
    speed_sd : float
        Prior standard deviation of a new track's speed [m/s].
    """

    def __init__(
        self,
        kind: str,
        ts: float,
        q: Array,
        r: Array,
        *,
        course: bool = False,
        speed_sd: float = 8.0,
    ) -> None:
        if kind not in ("cv", "ct"):
            raise ValueError(f"kind {kind!r}: cv or ct")
        self.kind, self.ts, self.course = kind, float(ts), course
        self.q, self.r = np.asarray(q, float), np.asarray(r, float)
        self.nx = 4 if kind == "cv" else 5
        self.nz = 3 if course else 2
        if self.q.shape != (self.nx, self.nx) or self.r.shape != (self.nz, self.nz):
            raise ValueError(f"Q must be {self.nx}x{self.nx} and R {self.nz}x{self.nz}")
        self.speed_sd = speed_sd
        self.f_cv = cv_matrices(self.ts, 0.0)[0]

    # ---------------------------------------------------------------- models
    def transition(self, x: Array) -> tuple[Array, Array]:
        """Predicted states (m, n) and the transition Jacobians (m, n, n)."""
        if self.kind == "cv":
            return x @ self.f_cv.T, np.broadcast_to(self.f_cv, (*x.shape[:-1], 4, 4))
        return _ct_step(x, self.ts), _jacobian(_ct_step, x, self.ts)

    def measure(self, x: Array) -> tuple[Array, Array]:
        """Predicted outputs (m, c) and the measurement Jacobians (m, c, n)."""
        m = x.shape[0]
        h = np.zeros((m, self.nz, self.nx))
        h[:, 0, 0] = h[:, 1, 1] = 1.0
        y = x[:, :2].copy()
        if self.course:
            if self.kind == "cv":
                vx, vy = x[:, 2], x[:, 3]
                sp2 = np.maximum(vx * vx + vy * vy, 1e-6)
                y = np.column_stack([y, np.arctan2(vy, vx)])
                h[:, 2, 2], h[:, 2, 3] = -vy / sp2, vx / sp2
            else:
                y = np.column_stack([y, x[:, 3]])
                h[:, 2, 3] = 1.0
        return y, h

    def initial(
        self, z: Array, speed: Array | None = None, course: Array | None = None
    ) -> tuple[Array, Array]:
        """States (m, n) and covariances (m, n, n) of tracks started on reports z (m, c),
        with the reported speed [m/s] and course [rad] where given (the course from the
        third column of z if measured), else at rest."""
        m = z.shape[0]
        x = np.zeros((m, self.nx))
        x[:, :2] = z[:, :2]
        p = np.zeros((m, self.nx, self.nx))
        p[:, :2, :2] = self.r[:2, :2]
        sp = np.zeros(m) if speed is None else np.nan_to_num(speed)
        if self.course:
            chi = z[:, 2]
        else:
            chi = np.zeros(m) if course is None else np.nan_to_num(course)
        if self.kind == "cv":
            x[:, 2], x[:, 3] = sp * np.cos(chi), sp * np.sin(chi)
            p[:, 2, 2] = p[:, 3, 3] = self.speed_sd**2
        else:
            x[:, 2], x[:, 3] = sp, chi
            p[:, 2, 2] = self.speed_sd**2
            p[:, 3, 3] = self.r[2, 2] + 0.05 if self.course else 0.1**2
            p[:, 4, 4] = 0.02**2
        return x, p

    # ---------------------------------------------------------------- a cycle
    def step(
        self,
        x: Array,
        p: Array,
        z: Array,
        measured: npt.NDArray[np.bool_],
        *,
        q: Array | None = None,
        r: Array | None = None,
    ) -> tuple[Array, Array, KinematicStep]:
        """One cycle of the tracks (m,): the measurement update where ``measured``, then the
        time update to the next cycle.

        ``x`` (m, n) and ``p`` (m, n, n) are the predictions for this cycle; returns the
        predictions for the next one and this cycle's outputs (innovation 0, z = y_pred
        where not measured). ``q`` (m, n, n) and ``r`` (m, c, c), where given, are each
        track's own Q and R in place of the tracker's (twins of other tunings).
        """
        q_all = self.q if q is None else q
        r_all = self.r if r is None else r
        y, h = self.measure(x)
        s = h @ p @ np.swapaxes(h, 1, 2) + r_all
        eps = np.where(measured[:, None], z - y, 0.0)
        if self.course:
            eps[:, 2] = wrap_angle(eps[:, 2])
        xu, pu = x.copy(), p.copy()
        idx = np.nonzero(measured)[0]
        if idx.size:
            hm, pm = h[idx], p[idx]
            k = pm @ np.swapaxes(hm, 1, 2) @ np.linalg.inv(s[idx])
            xu[idx] = x[idx] + np.einsum("mij,mj->mi", k, eps[idx])
            ikh = np.eye(self.nx) - k @ hm
            # Joseph form: stays symmetric positive definite in float arithmetic
            r_m = r_all if r is None else r_all[idx]
            pu[idx] = ikh @ pm @ np.swapaxes(ikh, 1, 2) + k @ r_m @ np.swapaxes(k, 1, 2)
        if self.kind == "ct":
            xu[:, 3] = wrap_angle(xu[:, 3])
        xn, fj = self.transition(xu)
        pn = fj @ pu @ np.swapaxes(fj, 1, 2) + q_all
        out = KinematicStep(y, eps, s, np.where(measured[:, None], z, y))
        return xn, 0.5 * (pn + np.swapaxes(pn, 1, 2)), out
