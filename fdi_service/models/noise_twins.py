"""Noise twins (beyond the chapter): copies of one filter with its Q or R scaled, to name a
mistuning and size it.

The tuning test (:mod:`fdi_service.monitor.families.tuning`) finds that a filter's noise
tuning changed from three scores of its innovations (log NIS, lag-1 cosine, log det S); which
noise and by how much depends on the model and the traffic. The twins answer it on the
window's own data: Kalman filters of the descriptor's model, fed with the filter's
measurements (and inputs), one nominal and one per hypothesis -- Q times k or R times k, k on
the log grid :data:`FACTORS` (1/64 ... 64, factors of 2). Their scores, averaged over the
window's samples, less the nominal twin's over the reference period, give each hypothesis'
predicted shift g(kind, k); the fit (:func:`fdi_service.core.noise_fit.fit_noise`)
compares the filter's observed shift with them. The twins only predict how the scores
*move*: a user's filter of the same kind differs in details (initialisation), which shifts
the twins' scores and the filter's alike and cancels in the differences.

Two kinds carry twins: the ship models (``ship3dof``: :class:`GridKalmanFilters`, the compiled
kernel) and the kinematic trackers (``cv``, ``ct``: :class:`KinematicTracker`). They give
each twin's innovations and covariances; the tuning family scores them as it scores the
filter's own. Pure numpy: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .kalman import GridKalmanFilters
from .kinematic import KinematicTracker
from .ship import ShipParameters

__all__ = ["FACTORS", "NoiseTwins", "TwinStep", "hypotheses", "kinematic_twins", "ship_twins"]

Array = npt.NDArray[np.float64]
#: the hypotheses' factors of Q or R (the nominal 1 excluded) [-]
FACTORS = 2.0 ** np.array([k for k in range(-6, 7) if k], dtype=float)


def hypotheses() -> list[tuple[float, float]]:
    """The twins' (Q factor, R factor): the nominal first, then Q x k, then R x k."""
    return [(1.0, 1.0)] + [(k, 1.0) for k in FACTORS] + [(1.0, k) for k in FACTORS]


@dataclass(frozen=True)
class TwinStep:
    """What the twins give for one batch's ships (n,): each twin's innovations (H, n, c) and
    their covariances (H, n, c, c); ``ok`` (n,) which carry an innovation (a report, on a
    track that ran before), ``age`` (n,) the twins' track ages [cycles]."""

    innovation: Array
    innovation_cov: Array
    ok: npt.NDArray[np.bool_]
    age: npt.NDArray[np.int64]


class NoiseTwins:
    """The nominal twin and the scaled ones of one filter, by ship slot; :meth:`step`
    advances them with a batch. Subclasses provide :meth:`_advance`."""

    def __init__(self, n_out: int) -> None:
        self.factors = np.array(hypotheses())  # (H, 2)
        self.n_hyp = self.factors.shape[0]
        self.n_out = n_out
        self.cap = 0
        #: per slot: the twins' track age [cycles], the filter's last track age (-1: none)
        self.age = np.zeros(0, np.int64)
        self.user_age = np.zeros(0, np.int64)

    def _grow(self, cap: int) -> None:
        """Room for ``cap`` slots (the existing keep theirs)."""
        for name, fill in (("age", 0), ("user_age", -1)):
            a = getattr(self, name)
            b = np.full(cap, fill, a.dtype)
            b[: self.cap] = a
            setattr(self, name, b)
        self.cap = cap

    def _advance(
        self,
        slots: npt.NDArray[np.intp],
        new: npt.NDArray[np.bool_],
        z: Array,
        u: Array,
        measured: npt.NDArray[np.bool_],
    ) -> tuple[Array, Array, npt.NDArray[np.bool_]]:
        """Step every twin's tracks of ``slots``; their innovations (H, n, c), covariances
        (H, n, c, c) and which carry an innovation (n,)."""
        raise NotImplementedError

    def step(
        self,
        slots: npt.NDArray[np.intp],
        track_age: npt.NDArray[np.int64],
        z: Array,
        u: Array,
        measured: npt.NDArray[np.bool_],
        n_slots: int,
    ) -> TwinStep:
        """Advance the twins with one batch of the filter: the ships in ``slots`` (n,), the
        filter's track ages (n,), its measurements z (n, c) and inputs u (n, q), which ships a
        report updated (n,); ``n_slots`` the fleet's slots. A track of the filter that started
        anew (its age did not grow) starts anew in the twins; ships not in the batch end."""
        if n_slots > self.cap:
            self._grow(max(n_slots, 2 * self.cap))
        prev = self.user_age[slots]
        new = (prev < 0) | (track_age <= prev)
        gone = np.ones(self.cap, bool)
        gone[slots] = False
        self.user_age[gone] = -1
        self.user_age[slots] = track_age
        eps, cov, ok = self._advance(slots, new, z, u, measured)
        self.age[slots] = np.where(new, 0, self.age[slots] + 1)
        return TwinStep(eps, cov, ok, self.age[slots].copy())


class _ShipNoiseTwins(NoiseTwins):
    """Noise twins of a ship-model filter (the compiled EKF kernel, one 'filter' per twin)."""

    def __init__(self, nominal: ShipParameters, q: Array, r: Array, ts: float) -> None:
        super().__init__(3)
        self.filters = GridKalmanFilters([nominal] * self.n_hyp, 0, q, r, ts)
        for j, (qf, rf) in enumerate(self.factors):
            self.filters.set_noise(j, float(qf), float(rf))

    def _grow(self, cap: int) -> None:
        super()._grow(cap)
        self.filters.resize(cap)

    def _advance(
        self,
        slots: npt.NDArray[np.intp],
        new: npt.NDArray[np.bool_],
        z: Array,
        u: Array,
        measured: npt.NDArray[np.bool_],
    ) -> tuple[Array, Array, npt.NDArray[np.bool_]]:
        # a restarted track: off for one step in every twin, so that the kernel starts it
        self.filters.tracked[:, slots[new]] = False
        out = self.filters.step_slots(slots, z, u)
        ok = out.tracked[0, slots] & measured & ~new
        return out.innovation[:, slots], out.innovation_cov[:, slots], ok


class _KinematicNoiseTwins(NoiseTwins):
    """Noise twins of a kinematic tracker (cv, ct), all twins stacked on one track axis."""

    def __init__(self, tracker: KinematicTracker) -> None:
        super().__init__(tracker.nz)
        self.tracker = tracker
        self.x = np.zeros((self.n_hyp, 0, tracker.nx))
        self.p = np.zeros((self.n_hyp, 0, tracker.nx, tracker.nx))
        self.q_rows = self.factors[:, 0, None, None] * tracker.q  # (H, nx, nx)
        self.r_rows = self.factors[:, 1, None, None] * tracker.r  # (H, c, c)

    def _grow(self, cap: int) -> None:
        old = self.cap
        super()._grow(cap)
        nx = self.tracker.nx
        x = np.zeros((self.n_hyp, cap, nx))
        p = np.zeros((self.n_hyp, cap, nx, nx))
        x[:, :old], p[:, :old] = self.x, self.p
        self.x, self.p = x, p

    def _advance(
        self,
        slots: npt.NDArray[np.intp],
        new: npt.NDArray[np.bool_],
        z: Array,
        u: Array,
        measured: npt.NDArray[np.bool_],
    ) -> tuple[Array, Array, npt.NDArray[np.bool_]]:
        h, n, trk = self.n_hyp, slots.size, self.tracker
        if new.any():
            x0, p0 = trk.initial(z[new])
            self.x[:, slots[new]] = x0
            self.p[:, slots[new]] = p0
        ok = measured & ~new
        xs = self.x[:, slots].reshape(h * n, -1)
        ps = self.p[:, slots].reshape(h * n, trk.nx, trk.nx)
        zz = np.broadcast_to(z, (h, n, z.shape[1])).reshape(h * n, -1)
        # a new track's first report is its initial state: no update of it
        mm = np.broadcast_to(measured & ~new, (h, n)).reshape(-1)
        q = np.repeat(self.q_rows, n, axis=0)
        r = np.repeat(self.r_rows, n, axis=0)
        xn, pn, out = trk.step(xs, ps, zz, mm, q=q, r=r)
        self.x[:, slots] = xn.reshape(h, n, -1)
        self.p[:, slots] = pn.reshape(h, n, trk.nx, trk.nx)
        c = trk.nz
        return out.innovation.reshape(h, n, c), out.innovation_cov.reshape(h, n, c, c), ok


def ship_twins(nominal: ShipParameters, q: Array, r: Array, ts: float) -> NoiseTwins:
    """Noise twins of a ship-model filter (its nominal model, Q, R and period [s])."""
    return _ShipNoiseTwins(nominal, q, r, ts)


def kinematic_twins(tracker: KinematicTracker) -> NoiseTwins:
    """Noise twins of a kinematic tracker (its descriptor's model, Q and R)."""
    return _KinematicNoiseTwins(tracker)
