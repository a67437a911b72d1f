"""Throughput of the simulator's local-filter bank: filter updates per second on one core.

One *update* is one (cell, ship) track's full EKF cycle of Eqs. 10.161-10.162 for the
6-state ship and its 3 measurements: innovation and its covariance, Cholesky solve for the
gain, Joseph-form measurement update, RK4 time update with the exact Jacobian, and
P = F P F^T + Q. Measured, in one process with BLAS pinned to one thread:

- ``compiled``: :class:`~fdi_service.models.kalman.GridKalmanFilters` as the simulator runs it
  (Numba kernel over every slot), at several bank sizes (cells x ships);
- ``numpy``: the same class with ``engine="numpy"`` (stacked arrays, batched solves);
- the baseline: one FilterPy ``KalmanFilter`` (dim_x = 6, dim_z = 3) per track, ``predict()``
  then ``update(z)`` in a Python loop -- the usual way to run many filters in Python. It does
  *less* per update than the bank (a fixed F, no RK4 or Jacobian), so the ratio understates
  the bank's advantage.

Each figure is the best of several timed repetitions (the least disturbed by the other
processes of a shared machine); the ratios are to the baseline measured in the same run.

    python -m benchmarks.filter_bank           # 1,000 ... 64,000 tracks
    python -m benchmarks.filter_bank --quick   # 1,000 tracks, shorter (CI)

Target (issue 7): >= 1 M updates/s at >= 1,000 tracks on one core.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fdi_service.models.kalman import GridKalmanFilters
from fdi_service.models.ship import SUPPLY_VESSEL, rk4_step
from vessel_sim.fleet import FleetConfig

RESULTS = Path(__file__).parent / "results"
Array = npt.NDArray[np.float64]
TARGET = 1_000_000


def _inputs(
    n_cells: int, n_ships: int, rng: np.random.Generator
) -> tuple[Array, Array, npt.NDArray[np.bool_]]:
    """Measurements around a straight track, inputs of the supply vessel's size, all covered."""
    z = np.zeros((n_cells, n_ships, 3))
    z[..., :2] = rng.normal(0.0, 1.0, (n_cells, n_ships, 2))
    z[..., 2] = rng.normal(0.0, 0.01, (n_cells, n_ships))
    u = rng.normal(0.0, 1.0, (n_ships, 3)) * np.array([1e4, 1e4, 1e6])
    return z, u, np.ones((n_cells, n_ships), bool)


def bank_rate(n_cells: int, n_ships: int, engine: str, seconds: float, repeats: int) -> float:
    """Best updates/s of GridKalmanFilters over ``repeats`` timed runs of ~``seconds`` each."""
    cfg = FleetConfig(ships=n_ships)
    bank = GridKalmanFilters(
        [SUPPLY_VESSEL] * n_cells,
        n_ships,
        cfg.process_noise(),
        cfg.measurement_noise(),
        cfg.ts,
        engine=engine,  # type: ignore[arg-type]
    )
    z, u, cov = _inputs(n_cells, n_ships, np.random.default_rng(1))
    for _ in range(3):  # start the tracks (and compile or load the kernel)
        bank.step(z, u, cov)
    t0 = time.perf_counter()
    bank.step(z, u, cov)
    per_step = max(time.perf_counter() - t0, 1e-6)
    steps = max(2, int(seconds / per_step))
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            bank.step(z, u, cov)
        best = max(best, steps * n_cells * n_ships / (time.perf_counter() - t0))
    return best


def filterpy_rate(n_filters: int, seconds: float, repeats: int) -> float:
    """Best updates/s of n FilterPy KalmanFilters stepped one by one in a Python loop."""
    from filterpy.kalman import KalmanFilter

    cfg = FleetConfig(ships=1)
    x0 = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    m_inv, d = SUPPLY_VESSEL.model_matrices()
    _, f = rk4_step(x0, np.zeros(3), m_inv, d, cfg.ts, with_jacobian=True)
    assert f is not None
    h = np.hstack([np.eye(3), np.zeros((3, 3))])
    filters = []
    for _ in range(n_filters):
        kf = KalmanFilter(dim_x=6, dim_z=3)
        kf.x = x0.copy()
        kf.F = f.copy()
        kf.H = h
        kf.Q = cfg.process_noise()
        kf.R = cfg.measurement_noise()
        kf.P = np.eye(6)
        filters.append(kf)
    z = np.random.default_rng(1).normal(0.0, 1.0, (n_filters, 3))
    t0 = time.perf_counter()
    for kf, zi in zip(filters, z, strict=True):
        kf.predict()
        kf.update(zi)
    steps = max(2, int(seconds / max(time.perf_counter() - t0, 1e-6)))
    best = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            for kf, zi in zip(filters, z, strict=True):
                kf.predict()
                kf.update(zi)
        best = max(best, steps * n_filters / (time.perf_counter() - t0))
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1,000 tracks, short runs (CI)")
    a = ap.parse_args(argv)
    seconds, repeats = (0.3, 3) if a.quick else (1.0, 5)
    sizes = [(4, 250)] if a.quick else [(4, 250), (16, 250), (16, 1000), (64, 1000)]

    t0 = time.perf_counter()
    base = filterpy_rate(1000, seconds, repeats)
    print(f"baseline  FilterPy KalmanFilter loop, 1,000 filters: {base:12,.0f} updates/s")
    rows: list[dict[str, Any]] = []
    for cells, ships in sizes:
        for engine in ("compiled", "numpy") if (cells, ships) == (4, 250) else ("compiled",):
            rate = bank_rate(cells, ships, engine, seconds, repeats)
            rows.append(
                dict(engine=engine, cells=cells, ships=ships, tracks=cells * ships, rate=rate)
            )
            print(
                f"{engine:9} {cells:3} cells x {ships:5} ships = {cells * ships:6,} tracks: "
                f"{rate:12,.0f} updates/s  ({rate / base:5.1f} x baseline)"
            )
    at_1000 = next(r["rate"] for r in rows if r["engine"] == "compiled" and r["tracks"] == 1000)
    ok = at_1000 >= TARGET
    print(
        f"compiled bank at 1,000 tracks: {at_1000:,.0f} updates/s "
        f"(target >= {TARGET:,}: {'met' if ok else 'NOT met'}); "
        f"{time.perf_counter() - t0:.0f} s wall"
    )
    RESULTS.mkdir(exist_ok=True)
    out = dict(
        machine=platform.processor() or platform.machine(),
        baseline_filterpy=base,
        rows=rows,
        target=TARGET,
        met=ok,
    )
    name = "filter_bank_quick.json" if a.quick else "filter_bank.json"
    (RESULTS / name).write_text(json.dumps(out, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
