"""The fused tests on large grids (issue 22): seconds per window and memory, block by block
against the dense path of before, in the same run.

The fused TS-ARMAX model has p = 23 L parameters on the ship model (L rules, 3 channels, 7
consequents and 2 centre coordinates each). Two costs grew faster than L:

- a step's sums J^T J and H H^T, O(n C p^2) dense, and its gradient, O(n C p): now in each
  ship's own rules (:mod:`fdi_service.core.blocks`), O(n C (R k)^2), R the rules a ship
  has, k = 23;
- a window's min-max tests, a QR of the other columns per rule, O(L p^3): now one pivoted
  QR and one triangular inverse for every rule (``LocalTests.minmax_tests``), O(p^3).

Each point is a fresh process (its peak RSS is the point's memory): the seeded fleet on a
g x g grid, 4 ships per cell, a reference of 150 steps after 30 of warm-up, windows of
N = 20 steps x ships, through the service's monitor in-process; the calibration is timed
apart, then the first windows. Modes: *now* (the monitor as it is) and *before* (the code
before issue 22: the step's gradient as dense rows and its sums as dense products over all
p columns, and the min-max test per rule, ``LocalTests.minmax_test``; the calibration is
the same in both). Each grid's windows must have the same statistics in both modes.

    python -m benchmarks.large_grids           # 4 x 4, 6 x 6, 8 x 8; both modes
    python -m benchmarks.large_grids --quick   # 4 x 4 and 6 x 6, now and before (CI)
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import multiprocessing
import resource
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).parent / "results"


@dataclass
class Point:
    grid: int
    p_fused: int
    mode: str  # "now" or "before" (module docstring)
    ships: int
    calibration_s: float
    windows: int
    window_s: float  # per window: its steps and its tests
    sums_s: float  # per window: the fused sums of its steps
    tests_s: float  # per window: the fused tests
    peak_mb: float
    statistics: list[float]  # the windows' fused global statistics (the same in both modes)


def _point(grid: int, mode: str, windows: int, out: Any) -> None:
    """One point, in a fresh process (the result goes on ``out``)."""
    import numpy as np

    from fdi_service.core.lsa import LocalTests
    from fdi_service.monitor import Monitor, MonitorConfig
    from fdi_service.monitor.families import fused
    from vessel_sim.fleet import Fleet, FleetConfig

    if mode == "before":

        def per_set(self: Any, x: Any, sets: Any, alpha: float) -> Any:
            return [self.minmax_test(x, c, alpha) for c in sets]

        def dense_rows(self: Any, rows: Any, wins: Any) -> None:
            (win,) = wins
            yts, g = self.model.gradient(rows.phi, rows.base, rows.w, rows.pos)
            res = yts - rows.target
            g2 = g.reshape(-1, g.shape[2])
            hrow = np.matmul(res[:, None, :], g)[:, 0]
            parts = {"fused_sum": hrow.sum(axis=0), "fused_gram": g2.T @ g2}
            if self.own_s:
                parts["fused_outer"] = hrow.T @ hrow
            for name, a in parts.items():
                old = getattr(win, name)
                setattr(win, name, a if old is None else old + a)
            win.fused_n += g.shape[0]

        LocalTests.minmax_tests = per_set  # type: ignore[method-assign,assignment]
        fused.FusedFamily.add_rows = dense_rows  # type: ignore[method-assign]
    spent = {"sums": 0.0, "tests": 0.0}

    def timed(name: str, f: Any) -> Any:
        def run(*a: Any, **k: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return f(*a, **k)
            finally:
                spent[name] += time.perf_counter() - t0

        return run

    fused.FusedFamily.add_rows = timed("sums", fused.FusedFamily.add_rows)  # type: ignore[method-assign]
    fused.FusedFamily.test = timed("tests", fused.FusedFamily.test)  # type: ignore[method-assign]
    ships = 4 * grid * grid
    fleet = Fleet(FleetConfig(ships=ships, rows=grid, cols=grid, seed=1))
    m = Monitor(MonitorConfig(window=20 * ships, calibration_steps=150, warmup=30))
    for d in fleet.descriptors():
        m.add_descriptor(d)
    fm = m.fleets["default"]
    t0 = time.perf_counter()
    while fm.phase != "monitoring":
        for b in fleet.step().estimates:
            m.ingest(b)
    cal_s = time.perf_counter() - t0
    spent.update(sums=0.0, tests=0.0)
    got: list[Any] = []
    t0 = time.perf_counter()
    while len(got) < windows:
        for b in fleet.step().estimates:
            got += m.ingest(b)
    dt = time.perf_counter() - t0
    assert fm.calibration is not None
    out.put(
        Point(
            grid=grid,
            p_fused=fm.calibration.p_fused,
            mode=mode,
            ships=ships,
            calibration_s=cal_s,
            windows=len(got),
            window_s=dt / len(got),
            sums_s=spent["sums"] / len(got),
            tests_s=spent["tests"] / len(got),
            peak_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            statistics=[d.global_.statistic if d.global_ else float("nan") for d in got],
        )
    )


def point(grid: int, mode: str, windows: int) -> Point:
    ctx = multiprocessing.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_point, args=(grid, mode, windows, q))
    p.start()
    r: Point = q.get(timeout=7200)
    p.join(timeout=60)
    return r


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="benchmarks.large_grids", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="4 x 4 and 6 x 6, both modes (CI)")
    ap.add_argument("--windows", type=int, default=2, help="windows measured per point")
    a = ap.parse_args(argv)
    plan = (
        [(4, "now"), (4, "before"), (6, "now"), (6, "before")]
        if a.quick
        else [(g, m) for g in (4, 6, 8) for m in ("now", "before")]
    )
    points = []
    for grid, mode in plan:
        print(f"  {grid} x {grid}, {mode} ...", flush=True)
        r = point(grid, mode, a.windows)
        print(
            f"{r.grid} x {r.grid} (p = {r.p_fused:5}, {r.ships} ships) {r.mode:6}: "
            f"{r.window_s:7.2f} s per window (fused sums {r.sums_s:6.2f} s, fused tests "
            f"{r.tests_s:6.2f} s), calibration {r.calibration_s:6.1f} s, peak RSS "
            f"{r.peak_mb:6.0f} MB",
            flush=True,
        )
        points.append(r)
    ok = True
    for g in sorted({r.grid for r in points}):
        pair = {r.mode: r for r in points if r.grid == g}
        if "now" in pair and "before" in pair:
            b, d = pair["now"], pair["before"]
            same = len(b.statistics) == len(d.statistics) and all(
                abs(x - y) <= 1e-6 * max(abs(y), 1.0)
                for x, y in zip(b.statistics, d.statistics, strict=True)
            )
            ok &= same
            print(
                f"{g} x {g}: now against before: {d.window_s / b.window_s:.1f}x faster per window "
                f"(tests {d.tests_s / max(b.tests_s, 1e-9):.1f}x, sums "
                f"{d.sums_s / max(b.sums_s, 1e-9):.1f}x); the same statistics: {same}"
            )
    RESULTS.mkdir(exist_ok=True)
    name = "large_grids_quick.json" if a.quick else "large_grids.json"
    (RESULTS / name).write_text(json.dumps([asdict(r) for r in points], indent=2) + "\n")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
