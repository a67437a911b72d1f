"""Alarm latency: from the close of a test window to the alarm on Zenoh and on HTTP (SSE).

The benchmark is the fleet's publisher itself: it runs the simulator's fleet in-process
(d11 +1 % in filter 2 from t = 2100 s) and publishes each step's batches over Zenoh at a fixed
rate, noting the wall time at which the last batch of every step leaves. A window closes when
the service has the last step it pools; so for every alarm,
latency = (arrival of the alarm) - (send time of the step the window ends on), measured for
the Zenoh alarm (``fdi/{fleet}/alarms/{filter}``) and for the SSE ``alarm`` event. It includes
both transports, the window's tests and the SQLite write. It also reports, in windows, the
delay from the fault's onset to the first isolation.

    python -m benchmarks.latency           # 8 ships, 5,000 steps at 100 steps/s
    python -m benchmarks.latency --quick   # 3,600 steps (CI)

Target (issue 7): <= 50 ms.
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from fdi_service.schema import (
    AlarmEvent,
    FaultCommand,
    descriptor_key,
    encode_estimates,
    estimates_key,
)
from fdi_service.zenoh_config import zenoh_config
from vessel_sim.fleet import Fleet, FleetConfig

from .api_load import free_port, wait_http

RESULTS = Path(__file__).parent / "results"
ONSET = 2100


def fleet_publishers(session: Any, fleet: Fleet) -> list[Any]:
    """Put the fleet's descriptors, then one reliable, blocking publisher per local filter
    (nothing is lost between the benchmark and the service)."""
    import zenoh

    for d in fleet.descriptors():
        session.put(descriptor_key(fleet.cfg.fleet, d.filter_id), d.model_dump_json())
    return [
        session.declare_publisher(
            estimates_key(fleet.cfg.fleet, l),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        for l in range(fleet.grid.n_cells)
    ]


def _sse(url: str, out: list[tuple[float, dict[str, Any]]], stop: threading.Event) -> None:
    """Collect (arrival time, data) of every SSE ``alarm`` event until ``stop`` (or until the
    service goes away at the end of the run)."""
    try:
        with httpx.stream("GET", url, timeout=httpx.Timeout(5.0, read=None)) as r:
            kind = ""
            for line in r.iter_lines():
                if stop.is_set():
                    return
                if line.startswith("event:"):
                    kind = line.split(":", 1)[1].strip()
                elif line.startswith("data:") and kind == "alarm":
                    out.append((time.perf_counter(), json.loads(line.split(":", 1)[1])))
    except httpx.HTTPError:
        return


def main(argv: list[str] | None = None) -> None:
    import zenoh

    p = argparse.ArgumentParser(prog="benchmarks.latency", description=__doc__)
    p.add_argument("--quick", action="store_true", help="3,600 steps (CI)")
    p.add_argument("--steps", type=int, default=None)
    p.add_argument("--rate", type=float, default=100.0, help="steps per second published")
    a = p.parse_args(argv)
    steps = a.steps or (3600 if a.quick else 5000)

    fleet = Fleet(FleetConfig(ships=8, path="eight", seed=0))
    ack = fleet.inject(FaultCommand(filter_id=2, param="d11", change=0.01, at=ONSET))
    assert ack.accepted, ack.message
    with tempfile.TemporaryDirectory() as tmp:
        hp, zp = free_port(), free_port()
        api = f"http://127.0.0.1:{hp}"
        log = open(Path(tmp) / "service.log", "w")
        svc = subprocess.Popen(
            [sys.executable, "-m", "fdi_service", "--db", f"{tmp}/fdi.sqlite", "--http",
             f"127.0.0.1:{hp}", "--zenoh-listen", f"tcp/127.0.0.1:{zp}"],
            stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )  # fmt: skip
        sent: dict[int, float] = {}
        zen: list[tuple[float, AlarmEvent]] = []
        sse: list[tuple[float, dict[str, Any]]] = []
        stop = threading.Event()
        try:
            wait_http(f"{api}/api/v1/health")
            with zenoh.open(zenoh_config(connect=[f"tcp/127.0.0.1:{zp}"])) as s:

                def on_alarm(smp: Any) -> None:
                    ev = AlarmEvent.model_validate_json(smp.payload.to_bytes())
                    zen.append((time.perf_counter(), ev))

                sub: Any = s.declare_subscriber("fdi/default/alarms/*", on_alarm)
                pubs = fleet_publishers(s, fleet)
                time.sleep(1.0)
                t0 = time.perf_counter()
                reader: threading.Thread | None = None
                for k in range(steps):
                    res = fleet.step()
                    for e in res.estimates:
                        pubs[e.filter_id].put(encode_estimates(e))
                    sent[k] = time.perf_counter()
                    if reader is None and k == 1000:  # the fleet exists: follow its events
                        url = f"{api}/api/v1/fleets/default/events"
                        reader = threading.Thread(target=_sse, args=(url, sse, stop), daemon=True)
                        reader.start()
                    lag = t0 + (k + 1) / a.rate - time.perf_counter()
                    if lag > 0:
                        time.sleep(lag)
                time.sleep(2.0)
                stop.set()
                sub.undeclare()
                reports = httpx.get(
                    f"{api}/api/v1/fleets/default/reports", params={"limit": 1000}, timeout=5
                ).json()
        finally:
            svc.terminate()
            svc.wait(timeout=20)
            log.close()

    ts = fleet.cfg.ts
    z_lat = [1e3 * (t - sent[int(round(ev.window_end / ts))]) for t, ev in zen if ev.filter_id >= 0]
    s_lat = [1e3 * (t - sent[int(round(d["window_end"] / ts))]) for t, d in sse]
    after = sorted((r for r in reports if r["window_end"] > ONSET), key=lambda r: r["window_index"])
    first = next((i for i, r in enumerate(after) if 2 in r["isolated"][:1]), None)
    print(f"alarm latency from the close of a window ({steps} steps at {a.rate:g} steps/s, "
          f"8 ships, d11 +1 % in filter 2 from {ONSET} s):")  # fmt: skip
    for name, lat in (("Zenoh fdi/default/alarms/*", z_lat), ("HTTP SSE alarm event", s_lat)):
        if not lat:
            print(f"  {name:<28} no alarm received")
            continue
        q = np.percentile(lat, [50, 90, 100])
        print(f"  {name:<28} n = {len(lat):3d}   median {q[0]:6.1f} ms   p90 {q[1]:6.1f} ms   "
              f"max {q[2]:6.1f} ms   (target <= 50 ms)")  # fmt: skip
    if first is None:
        print("  onset to isolation: filter 2 not isolated")
    else:
        r = after[first]
        print(f"  onset to isolation: window {first + 1} after the onset "
              f"({r['window_end'] - ONSET:.0f} s of simulated time)")  # fmt: skip
    RESULTS.mkdir(exist_ok=True)
    out = {"steps": steps, "rate": a.rate, "zenoh_ms": z_lat, "sse_ms": s_lat,
           "isolated_in_window": None if first is None else first + 1}  # fmt: skip
    (RESULTS / ("latency_quick.json" if a.quick else "latency.json")).write_text(
        json.dumps(out, indent=2) + "\n"
    )
    if not z_lat or not s_lat or first is None:
        raise SystemExit("no alarm measured")


if __name__ == "__main__":
    main()
