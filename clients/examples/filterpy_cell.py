"""A user's own local filter, monitored by fleet-fdi: one cell of the grid runs FilterPy
``KalmanFilter`` objects (one per ship it tracks) instead of the simulator's filter, and
publishes through :class:`clients.reporter.Reporter`; the other cells publish the simulator's
own filters the same way. The service cannot tell them apart.

    pip install -e '.[examples]'          # FilterPy
    fdi-service &                          # the monitor
    python -m clients.examples.filterpy_cell --cell 2 --steps 4000 \\
        --model-error d11=1% --error-at 2100

The FilterPy filter is the extended KF of the ship (10.161-10.162): each step its
``KalmanFilter`` gets F = the exact Jacobian of the RK4 step at the estimate and the affine
remainder f(x, u) - F x as its control term (B = I), so that ``predict`` propagates the
nonlinear model; ``update`` then takes the measurement (heading brought next to the
prediction, since ``KalmanFilter`` has no residual function). ``--model-error`` makes its
model wrong from ``--error-at`` [s] on: the fault the service should isolate.
"""

from __future__ import annotations

import argparse
import logging
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from fdi_service.models.ship import ShipParameters, rk4_step, wrap_angle
from fdi_service.schema import parse_change
from fdi_service.zenoh_config import DEFAULT_ENDPOINT, zenoh_config
from vessel_sim.fleet import Fleet, FleetConfig

from ..reporter import Reporter

log = logging.getLogger("filterpy_cell")
H = np.eye(3, 6)
BATCH_FIELDS = ("ship_ids", "track_age", "y_pred", "innovation", "innovation_cov", "u", "z")


class FilterPyCell:
    """FilterPy Kalman filters for the ships in one cell (created and dropped as ships come
    and go), with the simulator's start-up covariance."""

    def __init__(self, params: ShipParameters, q: np.ndarray, r: np.ndarray, ts: float):
        self.q, self.r, self.ts = q, r, ts
        self.set_parameters(params)
        self.filters: dict[int, Any] = {}
        self.age: dict[int, int] = {}
        self.p0 = np.zeros((6, 6))
        self.p0[:3, :3] = r
        self.p0[3:5, 3:5] = 4.0 * np.eye(2)
        self.p0[5, 5] = 4e-4

    def set_parameters(self, params: ShipParameters) -> None:
        m_inv, d = params.model_matrices()
        self.m_inv, self.d = m_inv[None], d[None]

    def step(self, z: np.ndarray, u: np.ndarray, covered: np.ndarray) -> dict[str, np.ndarray]:
        """Stop the tracks that left the cell, update the others with z (n, 3), start the
        newcomers, predict with u (n, 3).

        Returns the batch of the update (ships tracked before it), as Reporter.publish wants.
        """
        from filterpy.kalman import KalmanFilter

        for s in [s for s in self.filters if not covered[s]]:  # left the cell: track ends
            del self.filters[s], self.age[s]
        ids = sorted(self.filters)
        out: dict[str, list[Any]] = {k: [] for k in BATCH_FIELDS}
        for s in ids:
            kf = self.filters[s]
            y_pred = (H @ kf.x).ravel()
            zs = z[s].copy()
            zs[2] = y_pred[2] + wrap_angle(zs[2] - y_pred[2])  # heading next to the prediction
            kf.update(zs.reshape(3, 1), R=self.r, H=H)
            out["ship_ids"].append(s)
            out["track_age"].append(self.age[s])
            out["y_pred"].append(y_pred)
            out["innovation"].append(kf.y.ravel())
            out["innovation_cov"].append(kf.S)
            out["u"].append(u[s])
            out["z"].append(z[s])
        for new in np.nonzero(covered)[0].tolist():
            if new not in self.filters:
                kf = KalmanFilter(dim_x=6, dim_z=3)
                kf.x = np.concatenate([z[new], np.zeros(3)]).reshape(6, 1)
                kf.P = self.p0.copy()
                self.filters[new] = kf
                self.age[new] = 0
        for s, kf in self.filters.items():
            x = kf.x.ravel()
            xn, f = rk4_step(x[None], u[s][None], self.m_inv, self.d, self.ts, with_jacobian=True)
            assert f is not None
            kf.predict(u=(xn[0] - f[0] @ x).reshape(6, 1), B=np.eye(6), F=f[0], Q=self.q)
            self.age[s] += 1
        if not out["ship_ids"]:
            return {"ship_ids": np.zeros(0, np.int64), "track_age": np.zeros(0, np.int64),
                    "y_pred": np.zeros((0, 3)), "innovation": np.zeros((0, 3)),
                    "innovation_cov": np.zeros((0, 3, 3)), "u": np.zeros((0, 3)),
                    "z": np.zeros((0, 3))}  # fmt: skip
        return {k: np.array(v) for k, v in out.items()}


def main(argv: Sequence[str] | None = None) -> int:
    import zenoh

    p = argparse.ArgumentParser(prog="filterpy_cell", description=__doc__)
    p.add_argument("--fleet", default="default")
    p.add_argument("--cell", type=int, default=2, help="the cell run by FilterPy")
    p.add_argument("--ships", type=int, default=8)
    p.add_argument("--path", default="eight", choices=["circle", "eight", "complex"])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=3600)
    p.add_argument("--model-error", default=None, metavar="PARAM=CHANGE", help="e.g. d11=1%%")
    p.add_argument("--error-at", type=float, default=0.0, help="from this time [s]")
    p.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT")
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")

    fleet = Fleet(FleetConfig(fleet=a.fleet, ships=a.ships, path=a.path, seed=a.seed))
    cfg = fleet.cfg
    cell = FilterPyCell(cfg.vessel, cfg.process_noise(), cfg.measurement_noise(), cfg.ts)
    wrong = None
    if a.model_error:
        name, _, change = a.model_error.partition("=")
        wrong = cfg.vessel.changed(name, parse_change(change))
    descriptors = fleet.descriptors()
    descriptors[a.cell] = descriptors[a.cell].model_copy(update={"filter_kind": "filterpy-kf"})
    conf = zenoh_config(connect=a.zenoh_connect or [DEFAULT_ENDPOINT])
    with zenoh.open(conf) as s:
        reporters = [Reporter(s, d) for d in descriptors]
        for r in reporters:
            r.start()
        try:
            for k in range(a.steps):
                t = k * cfg.ts
                if wrong is not None and t >= a.error_at:
                    cell.set_parameters(wrong)
                    wrong = None
                    log.info("filter %d (FilterPy) now runs a wrong model", a.cell)
                res = fleet.step()
                for est in res.estimates:
                    if est.filter_id == a.cell:
                        batch = cell.step(res.z[a.cell], res.u, res.coverage[a.cell])
                        reporters[a.cell].publish(k, t, **batch)
                    else:
                        reporters[est.filter_id].publish(
                            k, t, est.ship_ids, est.track_age, est.y_pred, est.innovation,
                            est.innovation_cov, est.u, est.z,
                        )  # fmt: skip
            log.info("published %d steps", a.steps)
            time.sleep(3.0)  # Zenoh has no flush: let a slower subscriber take the last steps
        finally:
            for r in reporters:
                r.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
