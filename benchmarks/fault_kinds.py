"""The faults real trackers have, on the simulator's ship fleet: Q and R mistuned, a cell
sensor's bias and latency -- detected, isolated, named and sized.

Seeded realisations of the ship fleet (supply vessel, Ts = 1 s, 10 ships, 2x2 grid,
figure-eight, one sensor per cell) through the service's monitor with the tuning and sensor tests
on (``tuning = on``, ``sensor_test = on``: the ship models run them on request), warm-up 20
steps, a reference of 600, windows of N = 1000 samples. Per realisation one fault from t =
800 s (after the reference): filter 1's Q x10 or x0.1, filter 2's R x4 or x0.25, a bias of 2
sigma_R east in cell 2's sensor, a heading bias of 2 sigma_psi in cell 3's, a latency of 2
cycles in cell 1's, and one fault-free run. Reported per fault: the share of post-onset
windows (past a 200 s transient) that alarm and isolate the faulty filter, the share of
those that name the kind (``tuning:1:q_scale``, ``sensor:2:bias_x`` ...) and the share whose
95 % interval holds the true size; fault-free: the alarm rate of the enlarged alarm family
beside the binomial interval of its alpha (the windows of one realisation share its
reference, so the interval is a little too narrow; the realisations are given). Beside
benchmarks/detection.py, whose model-parameter study feeds the results page.

    python -m benchmarks.fault_kinds --quick   # CI: 1 realisation per fault
    python -m benchmarks.fault_kinds           # 6 realisations per fault (~10 min on 2 cores)
"""

from __future__ import annotations

import os

# Small stacked matrices: BLAS threads only contend on a 2-core machine (STYLE: 3-30x slower).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import time
from pathlib import Path
from typing import Any

from fdi_service.monitor import Monitor, MonitorConfig
from fdi_service.schema import Diagnosis
from vessel_sim.faults import fault_command
from vessel_sim.fleet import Fleet, FleetConfig

from .real_traffic import binomial_interval, sized

ONSET = 800.0
SETTLE = 200.0  # [s] after the onset: windows that start later are scored
STEPS = 2400
#: the quick form's floor of the detected, isolated and named share of every kind (_check)
QUICK_FLOOR = 0.75
#: twice the fleet's heading noise sigma_psi [rad]
SIGMA_PSI_2 = 2.0 * FleetConfig().sigma_psi
#: name -> (fault spec, the faulty filter, the test that names it, its true size)
FAULTS: dict[str, tuple[str, int, str, float]] = {
    "Q x10": ("filter=1,kind=q_scale,change=10", 1, "tuning:1:q_scale", 10.0),
    "Q x0.1": ("filter=1,kind=q_scale,change=0.1", 1, "tuning:1:q_scale", 0.1),
    "R x4": ("filter=2,kind=r_scale,change=4", 2, "tuning:2:r_scale", 4.0),
    "R x0.25": ("filter=2,kind=r_scale,change=0.25", 2, "tuning:2:r_scale", 0.25),
    "bias 2 sigma_R": ("sensor=2,kind=bias_x,change=2", 2, "sensor:2:bias_x", 2.0),
    "heading bias 2 sigma_psi": (
        f"sensor=3,kind=bias_psi,change={SIGMA_PSI_2!r}",
        3,
        "sensor:3:bias_psi",
        SIGMA_PSI_2,
    ),
    "latency 2 cycles": ("sensor=1,kind=latency,change=2", 1, "sensor:1:latency", 2.0),
}


def realisation(seed: int, spec: str | None) -> list[Diagnosis]:
    """One seeded run of the fleet with the fault ``spec`` from ONSET (None: fault-free)."""
    fleet = Fleet(FleetConfig(ships=10, seed=seed))
    if spec:
        ack = fleet.inject(fault_command(f"{spec},at={ONSET:g}", fleet.cfg.fleet))
        assert ack.accepted, ack.message
    cfg = MonitorConfig(
        warmup=20,
        calibration_steps=600,
        window=1000,
        tuning="on",
        sensor_test="on",
        fused_test=False,
    )
    m = Monitor(cfg)
    for d in fleet.descriptors():
        m.add_descriptor(d)
    out: list[Diagnosis] = []
    for _ in range(STEPS):
        for b in fleet.step().estimates:
            out += m.ingest(b)
    return out


def summarise(runs: list[list[Diagnosis]], l: int, test: str, size: float) -> dict[str, Any]:
    post = [d for r in runs for d in r if d.window_start >= ONSET + SETTLE]
    hits = [d for d in post if d.alarm and d.isolated[:1] == [l]]
    named = [d for d in hits if test in d.raised_by]
    return {
        "windows": len(post),
        "detect_isolate": len(hits) / max(len(post), 1),
        "named": len(named) / max(len(hits), 1),
        "sized": sum(sized(d, test, size, l) for d in named) / max(len(hits), 1),
        "raised": sorted({r for d in post for r in d.raised_by}),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 realisation per fault (CI)")
    ap.add_argument("--runs", type=int, default=None, help="realisations per fault (6)")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    a = ap.parse_args(argv)
    runs = a.runs or (1 if a.quick else 6)
    t0 = time.perf_counter()
    result: dict[str, Any] = {"runs": runs, "faults": {}}
    free: list[list[Diagnosis]] = []
    for i in range(runs):
        free.append(realisation(100 + i, None))
        print(f"[{time.perf_counter() - t0:6.1f} s] fault-free: run {i + 1}/{runs}", flush=True)
    windows = [d for r in free for d in r]
    alpha = MonitorConfig().alpha
    result["fault_free"] = {
        "windows": len(windows),
        "realisations": runs,
        "alarm_rate": sum(d.alarm for d in windows) / max(len(windows), 1),
        "alarm_interval": binomial_interval(len(windows), alpha),
    }
    for name, (spec, l, test, size) in FAULTS.items():
        done = []
        for i in range(runs):
            done.append(realisation(200 + i, spec))
            print(f"[{time.perf_counter() - t0:6.1f} s] {name}: run {i + 1}/{runs}", flush=True)
        result["faults"][name] = {"fault": spec, "filter": l, **summarise(done, l, test, size)}
    result["wall_s"] = round(time.perf_counter() - t0, 1)
    ff = result["fault_free"]
    lo, hi = ff["alarm_interval"]
    inside = "inside" if lo <= ff["alarm_rate"] <= hi else "OUTSIDE"
    print(
        f"\nfault-free: {ff['windows']} windows of {runs} realisation(s), alarm rate "
        f"{ff['alarm_rate']:.3f} (alpha {alpha:g}: 95 % interval {lo:.3f}-{hi:.3f}) {inside}"
    )
    for name, r in result["faults"].items():
        print(
            f"{name} ({r['fault']}, onset {ONSET:g} s): detected and isolated "
            f"{r['detect_isolate']:.2f} of {r['windows']} windows; named {r['named']:.2f}, "
            f"size inside its interval {r['sized']:.2f} of the detected; raised {r['raised']}"
        )
    a.out.mkdir(parents=True, exist_ok=True)
    out = a.out / ("fault_kinds_quick.json" if a.quick else "fault_kinds.json")
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"\nwrote {out} ({result['wall_s']} s)")
    return _check(result) if a.quick else 0


def _check(result: dict[str, Any]) -> int:
    """CI: the fault-free alarm rate at most its interval's top, and every fault kind
    detected, isolated and named in at least QUICK_FLOOR of its windows (measured with 6
    realisations: 0.94-1.00, docs/method.md; 13 windows of one realisation put a rate of
    0.95 at 0.75 or more with probability 0.99)."""
    bad = []
    ff = result["fault_free"]
    if ff["alarm_rate"] > ff["alarm_interval"][1]:
        bad.append(f"fault-free alarm rate {ff['alarm_rate']:.3f} above its interval")
    for name, r in result["faults"].items():
        got = r["detect_isolate"] * r["named"]
        if got < QUICK_FLOOR:
            bad.append(f"{name}: detected, isolated and named in {got:.2f} < {QUICK_FLOOR}")
    for line in bad:
        print(f"FAILED: {line}")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
