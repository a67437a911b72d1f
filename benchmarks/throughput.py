"""Sustained ingest of the service, fed over Zenoh: samples/s and memory (RSS).

The benchmark is the fleet's publisher: it runs the simulator's fleet in-process (the compiled
filter bank, ``python -m benchmarks.filter_bank``) and publishes each step's estimate batches
on loopback Zenoh (reliable, blocking congestion control: nothing is lost on the way) to a real
``fdi-service`` process, which decodes, aligns, fuses, forms the surrogate's rows, keeps the
running sums and runs the tests of every window, and stores the reports in SQLite. A *sample*
is one (local filter, ship) estimate.

Phases: the service calibrates on a short reference (``--calibration-steps``, ``--warmup``),
then the measurement runs for ``--seconds``:

- at ``--rate`` steps/s (default 50 Hz: 1,000 ships x 4 filters = 200,000 samples/s offered),
  the service's own counter (``fdi_ingest_samples_total`` on /metrics) gives the samples/s it
  processed; "keeps up" means it processed what was sent (lag at the end under one second);
- with ``--rate 0``, as fast as the publisher can send, so the figure is the saturated rate
  of the service (the publisher is then held back by the service's bounded queue).

Memory: the service's resident set (VmRSS, /proc) at the end of the measurement, and its peak
(VmHWM) -- which includes the reference period, whose samples the calibration needs at once.
The baseline in the same run: the RSS of an idle service (started, no fleet yet).

    python -m benchmarks.throughput           # 1,000 ships x 4 filters at 50 Hz, then x 16
    python -m benchmarks.throughput --quick   # 200 ships x 4 filters, short (CI)

Targets (issue 7): >= 200,000 samples/s sustained; RSS < 300 MB at 1,000 ships x 16 filters,
independent of the window length N.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import httpx

from clients.api_client import parse_metrics
from fdi_service.schema import encode_estimates
from fdi_service.zenoh_config import zenoh_config
from vessel_sim.fleet import Fleet, FleetConfig

from .api_load import free_port, wait_http
from .latency import fleet_publishers

RESULTS = Path(__file__).parent / "results"
ENV = dict(os.environ, PYTHONUNBUFFERED="1")


@dataclass
class Run:
    """What one measurement found (rates [1/s], memory [MB], times [s])."""

    ships: int
    grid: int
    window: int
    rate_steps: float
    samples_per_step: float
    offered: float
    processed: float
    keeps_up: bool
    lag_s: float
    dropped: int
    queue_max: int
    rss_idle_mb: float
    rss_mb: float
    anon_mb: float
    peak_mb: float
    calibration_s: float
    windows: int
    seconds: float
    fused: bool = True


def _mem_mb(pid: int) -> tuple[float, float, float]:
    """(VmRSS, VmHWM, anonymous part of the RSS) of a process [MB]; the rest of the RSS is
    file-backed pages (the libraries' code)."""
    text = Path(f"/proc/{pid}/status").read_text()
    rss = int(re.search(r"VmRSS:\s+(\d+)", text).group(1))  # type: ignore[union-attr]
    hwm = int(re.search(r"VmHWM:\s+(\d+)", text).group(1))  # type: ignore[union-attr]
    anon = int(re.search(r"RssAnon:\s+(\d+)", text).group(1))  # type: ignore[union-attr]
    return rss / 1024, hwm / 1024, anon / 1024


def _metrics(api: str) -> dict[str, float]:
    return parse_metrics(httpx.get(f"{api}/metrics", timeout=10).text)


def run(
    ships: int,
    grid: int,
    *,
    rate: float,
    seconds: float,
    window: int = 2000,
    calibration_steps: int = 100,
    warmup: int = 20,
    fused: bool = True,
) -> Run:
    """Start a service, calibrate it on the fleet, measure ``seconds`` at ``rate`` steps/s
    (``fused`` False: the service runs with ``--no-fused-test``)."""
    import zenoh

    fleet = Fleet(FleetConfig(ships=ships, rows=grid, cols=grid, seed=1))
    with tempfile.TemporaryDirectory() as tmp:
        hp, zp = free_port(), free_port()
        api = f"http://127.0.0.1:{hp}"
        log = open(Path(tmp) / "service.log", "w")
        svc = subprocess.Popen(
            [sys.executable, "-m", "fdi_service", "--db", f"{tmp}/fdi.sqlite",
             "--http", f"127.0.0.1:{hp}", "--zenoh-listen", f"tcp/127.0.0.1:{zp}",
             "--window", str(window), "--calibration-steps", str(calibration_steps),
             "--warmup", str(warmup), "--log-level", "WARNING",
             *([] if fused else ["--no-fused-test"])],
            stdout=log, stderr=subprocess.STDOUT, env=ENV,
        )  # fmt: skip
        try:
            wait_http(f"{api}/api/v1/health")
            time.sleep(1.0)
            rss_idle, _, _ = _mem_mb(svc.pid)
            with zenoh.open(zenoh_config(connect=[f"tcp/127.0.0.1:{zp}"])) as s:
                pubs = fleet_publishers(s, fleet)
                time.sleep(0.5)
                sent = 0
                steps_sent = 0

                def publish(n_steps: int) -> None:
                    nonlocal sent, steps_sent
                    for _ in range(n_steps):
                        for e in fleet.step().estimates:
                            pubs[e.filter_id].put(encode_estimates(e))
                            sent += e.ship_ids.size
                        steps_sent += 1

                # calibration: reference steps plus warm-up, then until the service monitors
                t_cal = time.perf_counter()
                publish(warmup + calibration_steps + 10)
                state = ""
                while state != "monitoring":
                    publish(5)
                    fleets = httpx.get(f"{api}/api/v1/fleets", timeout=30).json()
                    state = fleets[0]["state"] if fleets else ""
                    if time.perf_counter() - t_cal > 900:
                        raise RuntimeError("the service did not finish calibrating in 900 s")
                cal_s = time.perf_counter() - t_cal
                # measurement
                m0 = _metrics(api)
                sent0, t0 = sent, time.perf_counter()
                qmax = 0
                k = 0
                while time.perf_counter() - t0 < seconds:
                    publish(1)
                    k += 1
                    if rate > 0:
                        lag = t0 + k / rate - time.perf_counter()
                        if lag > 0:
                            time.sleep(lag)
                    if k % 25 == 0:
                        qmax = max(qmax, int(_metrics(api)["fdi_ingest_queue_depth"]))
                t1 = time.perf_counter()
                m1 = _metrics(api)
                # let the service drain what is queued: how far behind it was at the end
                lag_s = 0.0
                while _metrics(api)["fdi_ingest_samples_total"] - m0["fdi_ingest_samples_total"] < (
                    sent - sent0
                ):
                    time.sleep(0.05)
                    lag_s = time.perf_counter() - t1
                    if lag_s > 120:
                        break
                rss, peak, anon = _mem_mb(svc.pid)
                m2 = _metrics(api)
        finally:
            svc.terminate()
            svc.wait(timeout=30)
            log.close()
    dt = t1 - t0
    dropped = int(
        sum(v for n, v in m2.items() if n.startswith("fdi_ingest_dropped_total"))
        - sum(v for n, v in m0.items() if n.startswith("fdi_ingest_dropped_total"))
    )
    windows = int(sum(v for n, v in m2.items() if n.startswith("fdi_windows_total")))
    return Run(
        ships=ships,
        grid=grid,
        window=window,
        rate_steps=k / dt,
        samples_per_step=(sent - sent0) / max(k, 1),
        offered=(sent - sent0) / dt,
        processed=(m1["fdi_ingest_samples_total"] - m0["fdi_ingest_samples_total"]) / dt,
        keeps_up=lag_s < 1.0 and dropped == 0,
        lag_s=lag_s,
        dropped=dropped,
        queue_max=qmax,
        rss_idle_mb=rss_idle,
        rss_mb=rss,
        anon_mb=anon,
        peak_mb=peak,
        calibration_s=cal_s,
        windows=windows,
        seconds=dt,
        fused=fused,
    )


def show(r: Run) -> str:
    return (
        f"{r.ships:6,} ships x {r.grid * r.grid:2} filters, N = {r.window:6,}"
        f"{'' if r.fused else ', no fused test'}: "
        f"offered {r.offered:9,.0f}/s ({r.rate_steps:5.1f} steps/s), "
        f"processed {r.processed:9,.0f} samples/s, "
        f"{'keeps up' if r.keeps_up else f'behind {r.lag_s:.1f} s'}, dropped {r.dropped}, "
        f"queue max {r.queue_max}; RSS {r.rss_mb:6.1f} MB (anonymous {r.anon_mb:.1f}, "
        f"idle {r.rss_idle_mb:.1f}, "
        f"peak {r.peak_mb:.1f}); calibration {r.calibration_s:.0f} s, {r.windows} windows"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="benchmarks.throughput", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="200 ships x 4 filters, 10 s (CI)")
    ap.add_argument("--ships", type=int, default=None)
    ap.add_argument("--rate", type=float, default=50.0, help="steps/s published; 0 = flat out")
    ap.add_argument("--seconds", type=float, default=None, help="length of each measurement")
    ap.add_argument(
        "--only", type=int, default=None, help="run only this row of the plan (0-based)"
    )
    a = ap.parse_args(argv)
    seconds = a.seconds or (10.0 if a.quick else 60.0)
    ships = a.ships or (200 if a.quick else 1000)
    plan: list[tuple[int, int, int, float]] = [(ships, 2, 2000, a.rate)]
    if not a.quick:
        # 16 filters: the memory target, at 5 steps/s, which the service sustains at both N
        # (the fused model has 4x the parameters, so each fused sample costs ~16x the 2x2
        # grid's, see scaling.py); memory is compared at a sustained rate, since in
        # saturation the queue adds up to --queue-mb of backlog
        plan += [
            (ships, 2, 20000, a.rate),
            (ships, 2, 2000, 0.0),
            (ships, 4, 2000, 5.0),
            (ships, 4, 20000, 5.0),
        ]
    if a.only is not None:
        plan = [plan[a.only]]
    runs = []
    for n, g, w, rate in plan:
        r = run(n, g, rate=rate, seconds=seconds, window=w)
        print(show(r), flush=True)
        runs.append(r)
    first = runs[0]
    target = "" if a.quick else " (target >= 200,000 at 1,000 ships x 4 filters x 50 Hz)"
    print(
        f"{first.ships:,} ships at {first.rate_steps:.0f} steps/s: "
        f"{first.offered:,.0f} samples/s offered, "
        f"{'kept up' if first.keeps_up else 'not kept up'}{target}"
    )
    RESULTS.mkdir(exist_ok=True)
    name = "throughput_quick.json" if a.quick else "throughput.json"
    (RESULTS / name).write_text(json.dumps([asdict(r) for r in runs], indent=2) + "\n")
    return 0 if all(r.dropped == 0 for r in runs) else 1


if __name__ == "__main__":
    raise SystemExit(main())
