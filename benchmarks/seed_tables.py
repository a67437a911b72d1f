"""The chapter's tables of Section 10.2.8, reproduced beside its numbers.

- Table 10.1: variance of the state estimates (x, y, psi) with the EKF and the PF
  (N = 1000 particles), dynamic positioning on a circle with the coastal radar
  (:mod:`vessel_sim.positioning`); here the variance of the estimation error after a
  300-step transient, over seeds.
- Table 10.2: PF cycle time (one measurement and one time update) for 800 ... 2200
  particles, 12-state model, and the variance of the heading estimate's error. The chapter's
  Matlab on a 2 GHz Core Duo took 0.355-1.097 s per cycle; the times here are medians of
  repeated cycles, with the 6-state model beside them (compiled, and the stacked-numpy engine
  as the baseline of the same run).
- Disturbance estimation error of the EKF and the PF (mean and sd after the transient).
- DFNKF (Section 10.3): disturbance-estimation error and tracking error of the hovercraft
  under flatness control with compensation, for two disturbance-noise settings.
- Table 10.3: RMSE of the USV's six states under estimation-based nonlinear H-infinity
  control (only x, y measured, sigma = 1 cm; H-infinity KF, theta = 0.1), five paths
  (:mod:`vessel_sim.usv_tracking`), with the range of rho the controller used.

    python -m benchmarks.seed_tables --quick   # CI: 2 seeds, short runs
    python -m benchmarks.seed_tables           # 6 seeds, 1500 steps
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import time
from dataclasses import replace

import numpy as np

from vessel_sim.filters.joint import ParticleFilter
from vessel_sim.positioning import PositioningConfig, simulate
from vessel_sim.references import HOVERCRAFT_PATHS
from vessel_sim.usv_tracking import simulate_flat, simulate_usv

CHAPTER_10_1 = {"EKF": (5.24e-2, 8.52e-2, 1.94e-1), "PF": (17.03e-2, 6.80e-2, 7.47e-3)}
CHAPTER_10_3 = (
    (0.677e-4, 0.499e-4, 0.355e-4, 0.001e-4, 0.001e-4, 0.002e-4),
    (2.412e-4, 4.845e-4, 0.418e-4, 0.856e-4, 0.001e-4, 0.001e-4),
    (4.556e-4, 5.851e-4, 5.945e-4, 2.493e-4, 0.038e-4, 9.418e-4),
    (3.993e-4, 8.129e-4, 3.710e-4, 3.450e-4, 0.047e-4, 4.528e-4),
    (2.554e-4, 1.549e-4, 0.679e-4, 1.280e-4, 0.003e-4, 0.020e-4),
)
CHAPTER_10_2 = {
    800: (0.355, 2.733e-1),
    1000: (0.463, 7.473e-3),
    1300: (0.577, 1.153e-2),
    1600: (0.775, 1.647e-3),
    1900: (0.975, 8.905e-2),
    2200: (1.097, 7.817e-3),
}


def _cycle_time(n: int, states: int, repeats: int, engine: str = "compiled") -> float:
    """Median wall time of one PF cycle with ``n`` particles [s]."""
    cfg = PositioningConfig()
    r = cfg.measurement_noise()
    q = cfg.process_noise()
    idx = np.r_[0:3, 6:9] if states == 6 else np.arange(12)
    x0 = np.zeros(12)
    x0[6] = 1.0
    pf = ParticleFilter(
        cfg.vessel,
        q[np.ix_(idx, idx)],
        r,
        cfg.ts,
        cfg.radar,
        x0[idx],
        np.eye(states) * 1e-2,
        n,
        engine=engine,  # type: ignore[arg-type]
    )
    z = cfg.radar.measure(x0)
    u = np.array([8e4, 0.0, 0.0])
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        pf.update(z)
        pf.predict(u)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="the short form CI runs")
    a = p.parse_args(argv)
    seeds = range(2 if a.quick else 6)
    steps = 600 if a.quick else 1500
    base = PositioningConfig(path="circle", steps=steps)
    print(
        f"Section 10.2.8 tables: supply vessel, circle, Ts = 1 s, {steps} steps, seeds {len(seeds)}"
    )
    var: dict[str, list[np.ndarray]] = {"EKF": [], "PF": []}
    derr: dict[str, list[np.ndarray]] = {"EKF": [], "PF": []}
    runs: dict[int, list[float]] = {}
    ns = (800, 1000) if a.quick else tuple(CHAPTER_10_2)
    for s in seeds:
        for name, kind in (("EKF", "ekf"), ("PF", "pf")):
            res = simulate(replace(base, filter=kind, seed=s))  # type: ignore[arg-type]
            e = res.estimation_error()[300:]
            var[name].append(e.var(axis=0))
            derr[name].append((res.d_hat - res.d)[300:])
        for n in ns:
            res = simulate(replace(base, filter="pf", seed=s, n_particles=n))
            runs.setdefault(n, []).append(float(res.estimation_error()[300:, 2].var()))
    print("\nTable 10.1: variance of the estimation error, x [m^2], y [m^2], psi [rad^2]")
    for name in ("EKF", "PF"):
        v = np.mean(var[name], axis=0)
        ch = CHAPTER_10_1[name]
        print(
            f"  {name:>3}: {v[0]:9.3e} {v[1]:9.3e} {v[2]:9.3e}   chapter "
            f"{ch[0]:9.3e} {ch[1]:9.3e} {ch[2]:9.3e} (units not stated)"
        )
    print(
        "\nTable 10.2: PF cycle time [ms] (12-state / 6-state; 6-state in stacked numpy, the"
        " baseline) and var(psi error) [rad^2]"
    )
    reps = 100 if a.quick else 400
    t6 = {}
    for n in ns:
        t12 = _cycle_time(n, 12, reps // 4)
        t6[n] = _cycle_time(n, 6, reps)
        t6_np = _cycle_time(n, 6, reps // 4, "numpy")
        ch_t, ch_v = CHAPTER_10_2[n]
        print(
            f"  N = {n:4d}: {1e3 * t12:6.3f} / {1e3 * t6[n]:6.3f} ms (numpy {1e3 * t6_np:6.3f},"
            f" ratio {t6_np / t6[n]:4.2f}), var {np.mean(runs[n]):9.3e}"
            f"   chapter {1e3 * ch_t:6.0f} ms, var {ch_v:9.3e}"
        )
    verdict = "met" if t6[1000] <= 0.3e-3 else "NOT met"
    print(f"  target: 6-state cycle at N = 1000 <= 0.3 ms: {1e3 * t6[1000]:.3f} ms, {verdict}")
    print("\ndisturbance estimation error after 300 steps, mean +- sd [N, N, N m]")
    for name in ("EKF", "PF"):
        d = np.concatenate(derr[name])
        m, sd = d.mean(axis=0), d.std(axis=0)
        print(
            f"  {name:>3}: "
            + "  ".join(f"{mi:9.3g} +- {si:8.3g}" for mi, si in zip(m, sd, strict=True))
        )
    print("\nDFNKF (hovercraft, flatness control, yaw-moment disturbance 0.05 sin(0.2 t)):")
    for noise in ((1e-3, 1e-1), (1e-6, 1e-4)):
        fr = simulate_flat(HOVERCRAFT_PATHS[0], steps=6000, disturbance_noise=noise)
        err = fr.d_hat[3000:] - fr.d_flat[3000:]
        sig = np.sqrt(np.mean(fr.d_flat[3000:] ** 2))
        pos = np.sqrt(np.mean(fr.rmse(3000)[:2] ** 2))
        print(
            f"  disturbance noise {noise}: estimate RMSE {np.sqrt(np.mean(err**2)):.3f} "
            f"(signal {sig:.3f}) [m/s^4], tracking RMSE {pos:.4f} m"
        )
    print("\nTable 10.3: RMSE of the USV's states x, y, psi, u, v, r [m, m, rad, m/s, m/s, rad/s]")
    for i, path in enumerate(HOVERCRAFT_PATHS):
        run = simulate_usv(path, steps=600 if a.quick else 1500)
        rm = run.rmse(200 if a.quick else 500)
        print(
            f"  path {i + 1} ({path.name:>9}): "
            + " ".join(f"{v:8.2e}" for v in rm)
            + f"  rho {run.rho.min():.3g}-{run.rho.max():.3g}"
        )
        print(f"  {'chapter':>19}: " + " ".join(f"{v:8.2e}" for v in CHAPTER_10_3[i]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
