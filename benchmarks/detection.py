"""Seeded Monte Carlo of the service's tests through the same core and monitor code.

For each seed, a fleet (8 ships, 2x2 grid, independent sensors, Ts = 1 s) runs in process
through :class:`fdi_service.monitor.Monitor` with the service's defaults (reference 300-1799,
N = 2000, alpha = 1 %): fault-free, and with one parameter of a random filter changed by
delta from 200 s after the reference ends. Printed: the per-window false-alarm rate of every
detection test with a binomial 95 % interval, and per (parameter, delta) the detection rate
and the isolation success (the faulty filter ranked first) over the windows after the onset.

    python -m benchmarks.detection --quick   # CI: d11 and d33 at 1 %, a few seeds
    python -m benchmarks.detection           # more seeds, parameters and deltas
"""

from __future__ import annotations

import os

# Small stacked matrices: BLAS threads only contend on a 2-core machine (STYLE: 3-30x slower).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy import stats

from fdi_service.monitor import Monitor, MonitorConfig
from fdi_service.schema import Diagnosis, FaultCommand
from vessel_sim.fleet import Fleet, FleetConfig


@dataclass(frozen=True)
class Case:
    seed: int
    path: str
    param: str | None
    delta: float
    steps: int
    calibration_steps: int = 1500
    onset: float = 2000.0  # [s]
    physical: bool = False


@dataclass(frozen=True)
class Outcome:
    case: Case
    faulty: int
    windows: int  # windows entirely after the onset (or all, fault-free)
    global_alarms: int
    any_alarms: int
    detected: int  # faulty runs: windows with an alarm
    isolated: int  # faulty runs: windows with the faulty filter ranked first
    phys_alarms: int = 0  # windows where any physical-parameter test fired
    phys_named: int = 0  # faulty runs: windows where the top physical test is (filter, param)


def run(case: Case) -> Outcome:
    fleet = Fleet(FleetConfig(ships=8, path=case.path, seed=case.seed))
    rng = np.random.default_rng(10_000 + case.seed)
    faulty = int(rng.integers(0, 4))
    if case.param is not None:
        cmd = FaultCommand.model_validate(
            {"filter_id": faulty, "param": case.param, "change": case.delta, "at": case.onset}
        )
        fleet.inject(cmd)
    mon = Monitor(MonitorConfig(calibration_steps=case.calibration_steps, physical=case.physical))
    for d in fleet.descriptors():
        mon.add_descriptor(d)
    diags = []
    for _ in range(case.steps):
        for e in fleet.step().estimates:
            diags.extend(mon.ingest(e))
    if case.param is not None:
        diags = [d for d in diags if d.window_start >= case.onset]
    return Outcome(
        case=case,
        faulty=faulty,
        windows=len(diags),
        global_alarms=sum(d.global_.exceeded for d in diags),
        any_alarms=sum(d.alarm for d in diags),
        detected=sum(d.alarm for d in diags),
        isolated=sum(d.isolated[:1] == [faulty] for d in diags),
        phys_alarms=sum(any(p.exceeded for p in d.physical) for d in diags),
        phys_named=sum(_named(d, faulty, case.param) for d in diags),
    )


def _named(d: Diagnosis, faulty: int, param: str | None) -> bool:
    fired = [p for p in d.physical if p.exceeded]
    if not fired or param is None:
        return False
    top = max(fired, key=lambda p: p.statistic)
    return (top.filter_id, top.param) == (faulty, param)


def _ci(k: int, n: int) -> str:
    lo, hi = stats.binomtest(k, n).proportion_ci(0.95) if n else (np.nan, np.nan)
    return f"{k / max(n, 1):.3f} [{lo:.3f}, {hi:.3f}] ({k}/{n})"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--quick", action="store_true", help="the short form CI runs")
    p.add_argument("--seeds", type=int, default=None)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--calibration-steps", type=int, default=1500, help="reference length")
    p.add_argument("--fault-free-only", action="store_true")
    p.add_argument("--physical", action="store_true", help="also the physical-parameter test")
    a = p.parse_args(argv)
    seeds = a.seeds or (3 if a.quick else 12)
    params = (
        [("d11", 0.01), ("d33", 0.01)]
        if a.quick
        else [(p_, d) for p_ in ("d11", "d33", "m11", "d22") for d in (0.005, 0.01)]
    )
    if a.fault_free_only:
        params = []
    cal = a.calibration_steps
    steps = 2300 + cal  # warm-up 300, reference, then 8 windows of 250 steps
    onset = 500.0 + cal
    ph = a.physical
    cases = [Case(s, "eight", None, 0.0, steps, cal, onset, ph) for s in range(seeds)]
    cases += [
        Case(100 + s, "eight", p_, d, steps, cal, onset, ph)
        for p_, d in params
        for s in range(seeds)
    ]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(a.workers) as ex:
        out = list(ex.map(run, cases))
    wall = time.perf_counter() - t0
    free = [o for o in out if o.case.param is None]
    n = sum(o.windows for o in free)
    print(
        f"fleet-fdi detection benchmark: {len(cases)} runs, {wall:.0f} s wall, eight, 8 ships, "
        f"2x2 grid, reference {cal} steps, N = 2000, alpha = 1 % family-wise"
    )
    print("\nfault-free, per window (target: the family's rate <= alpha = 0.01):")
    print(
        f"  fused global at alpha/4 (reported only): {_ci(sum(o.global_alarms for o in free), n)}"
    )
    print(f"  any bank test, 4 at alpha/4 (the alarm): {_ci(sum(o.any_alarms for o in free), n)}")
    if ph:
        k = sum(o.phys_alarms for o in free)
        print(f"  any physical-parameter test, 36 at alpha/36 (reported only): {_ci(k, n)}")
    print("\nfaulty, per window after the onset (faulty filter drawn at random):")
    print(f"  {'param':>5} {'delta':>6}  {'detected':>28}  {'isolated (ranked first)':>28}")
    for p_, d in params:
        rows = [o for o in out if o.case.param == p_ and o.case.delta == d]
        m = sum(o.windows for o in rows)
        print(
            f"  {p_:>5} {d * 100:5.2f}%  {_ci(sum(o.detected for o in rows), m):>28}  "
            f"{_ci(sum(o.isolated for o in rows), m):>28}"
        )
        if ph:
            k = sum(o.phys_named for o in rows)
            print(f"  {'':>14}physical test names the (filter, parameter): {_ci(k, m)}")
    if a.quick:
        fa = sum(o.any_alarms for o in free) / max(n, 1)
        d11 = [o for o in out if o.case.param == "d11"]
        iso = sum(o.isolated for o in d11) / max(sum(o.windows for o in d11), 1)
        ok = fa <= 0.05 and iso >= 0.8
        print(
            f"\nquick check: family false-alarm rate {fa:.3f} <= 0.05 and d11 1 % isolation "
            f"{iso:.2f} >= 0.8: {'ok' if ok else 'FAILED'}"
        )
        return 0 if ok else 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
