"""Scaling of the service: throughput and memory against the number of ships and the grid.

Each point is one :func:`benchmarks.throughput.run`: a real ``fdi-service`` process fed over
loopback Zenoh by the in-process fleet, flat out (the publisher is held back only by the
service's bounded queue), measured after the calibration. Two series:

- ships (10 ... 10,000) on the 2 x 2 grid: cost per sample must stay flat (cost linear in
  ships), i.e. samples/s about constant once a step carries enough ships to amortise the
  per-step work;
- grid (2 x 2 ... 8 x 8) at 100 ships, with the fused test off (``--no-fused-test``: the
  per-filter bank and its alarm family, linear in L) and, up to 4 x 4, on: the fused
  TS-ARMAX model has p = L (C q + 2) parameters (L filters, C channels, q regressors; 1,472
  on 8 x 8), its per-sample gradient and sensitivity matrix cost O(p^2) = O(L^2) and the
  min-max test of every filter O(L p^3) = O(L^4) per window.

The reference period is sized to about 100,000 fused samples (at most 300 steps, at least
50), so that the calibration's memory is comparable across points. Prints a table, writes
``results/scaling.json`` and ``results/scaling.png`` (with matplotlib, the ``plots`` extra).

    python -m benchmarks.scaling           # ships 10 ... 10,000; grids 2 x 2 ... 8 x 8
    python -m benchmarks.scaling --quick   # ships 10, 100, 300; grids 2 x 2, 3 x 3 (CI)
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
from dataclasses import asdict
from pathlib import Path

from .throughput import RESULTS, Run, run, show


def _calibration_steps(ships: int) -> int:
    return int(min(300, max(50, 100_000 // ships)))


def _plot(ship_runs: list[Run], grid_runs: list[Run], out: Path) -> Path | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib not installed: no figure (pip install -e '.[plots]')")
        return None
    fig, ax = plt.subplots(2, 2, figsize=(10, 7))
    xs = [r.ships for r in ship_runs]
    ax[0, 0].loglog(xs, [r.processed for r in ship_runs], "o-")
    ax[0, 0].set(xlabel="ships (2 x 2 grid)", ylabel="samples / s processed")
    ax[1, 0].semilogx(xs, [r.rss_mb for r in ship_runs], "o-", label="steady RSS")
    ax[1, 0].semilogx(xs, [r.peak_mb for r in ship_runs], "s--", label="peak (calibration)")
    ax[1, 0].set(xlabel="ships (2 x 2 grid)", ylabel="memory [MB]")
    ax[1, 0].legend()
    for fused, mark in ((False, "o-"), (True, "s--")):
        runs = [r for r in grid_runs if r.fused == fused]
        cells = [r.grid * r.grid for r in runs]
        label = "fused test on" if fused else "fused test off"
        ax[0, 1].loglog(cells, [r.processed for r in runs], mark, label=label)
        ax[1, 1].plot(cells, [r.rss_mb for r in runs], mark, label=f"steady RSS, {label}")
    ax[0, 1].set(xlabel="local filters (grid cells), 100 ships", ylabel="samples / s processed")
    ax[0, 1].legend()
    ax[1, 1].set(xlabel="local filters (grid cells), 100 ships", ylabel="memory [MB]")
    ax[1, 1].legend()
    for a in ax.flat:
        a.grid(True, which="both", alpha=0.3)
    fig.suptitle("fdi-service ingest over Zenoh, flat out (benchmarks/scaling.py)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="benchmarks.scaling", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="a few small points (CI)")
    ap.add_argument("--seconds", type=float, default=None, help="measurement per point [s]")
    a = ap.parse_args(argv)
    seconds = a.seconds or (5.0 if a.quick else 20.0)
    ships = [10, 100, 300] if a.quick else [10, 100, 1000, 3000, 10000]
    grids = [2, 3] if a.quick else [2, 4, 6, 8]
    fused_grids = [2] if a.quick else [2, 3, 4]
    ship_runs, grid_runs = [], []
    for n in ships:
        r = run(n, 2, rate=0.0, seconds=seconds, calibration_steps=_calibration_steps(n))
        print(show(r), flush=True)
        ship_runs.append(r)
    for g, fused in [(g, False) for g in grids] + [(g, True) for g in fused_grids]:
        r = run(
            100,
            g,
            rate=0.0,
            seconds=seconds,
            calibration_steps=_calibration_steps(100),
            fused=fused,
        )
        print(show(r), flush=True)
        grid_runs.append(r)
    print("\nships  filters  fused  samples/step  samples/s   us/sample  RSS [MB]  peak [MB]")
    for r in ship_runs + grid_runs:
        print(
            f"{r.ships:6} {r.grid * r.grid:7} {'on' if r.fused else 'off':>6} "
            f"{r.samples_per_step:13.0f} {r.processed:10,.0f} "
            f"{1e6 / max(r.processed, 1e-9):10.2f} {r.rss_mb:9.1f} {r.peak_mb:10.1f}"
        )
    big = [r for r in ship_runs if r.ships >= 100]
    if len(big) >= 2:
        lo, hi = big[0], big[-1]
        print(
            f"cost per sample from {lo.ships} to {hi.ships} ships: x "
            f"{lo.processed / max(hi.processed, 1e-9):.2f} (1 = linear in ships)"
        )
    RESULTS.mkdir(exist_ok=True)
    stem = "scaling_quick" if a.quick else "scaling"
    (RESULTS / f"{stem}.json").write_text(
        json.dumps(
            {"ships": [asdict(r) for r in ship_runs], "grid": [asdict(r) for r in grid_runs]},
            indent=2,
        )
        + "\n"
    )
    png = _plot(ship_runs, grid_runs, RESULTS / f"{stem}.png")
    if png is not None:
        print(f"figure: {png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
