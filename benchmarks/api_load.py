"""HTTP load on ``GET /api/v1/fleets/{fleet}/filters`` while the service ingests a fleet.

Starts ``fdi-service`` and ``fleet-sim run`` (100 ships, 2x2 grid, 10 steps per second, i.e.
ten times real time at Ts = 1 s: 4,000 samples/s, with a test window every 5 steps once
calibrated) as processes on loopback,
waits for the calibration, then loads the endpoint with wrk (Debian's ``wrk``: C, so the load
generator costs the server little) for a bounded time and prints requests/s and latency
percentiles. The baseline in the same run: a bare FastAPI app answering a JSON body of the
same size from an ``async def`` route (FastAPI's fastest form), same wrk settings, nothing
else running.

    python -m benchmarks.api_load           # 100 ships, 20 s per measurement
    python -m benchmarks.api_load --quick   # 20 ships, 5 s (CI)

Targets (issue 5): >= 2,000 requests/s and p99 < 50 ms on this machine.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

ENV = dict(os.environ, PYTHONUNBUFFERED="1", OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
RESULTS = Path(__file__).parent / "results"

BARE_APP = """
import json, sys
from fastapi import FastAPI
from fastapi.responses import Response
import uvicorn
body = open(sys.argv[2], "rb").read()
app = FastAPI()
@app.get("/filters")
async def filters() -> Response:
    return Response(body, media_type="application/json")
uvicorn.run(app, host="127.0.0.1", port=int(sys.argv[1]), log_level="warning")
"""


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_http(url: str, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if httpx.get(url, timeout=2).status_code < 500:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise RuntimeError(f"{url} did not answer within {timeout} s")


def _ms(text: str) -> float:
    m = re.fullmatch(r"([\d.]+)(us|ms|s)", text)
    if m is None:
        raise ValueError(f"wrk latency {text!r}")
    return float(m[1]) * {"us": 1e-3, "ms": 1.0, "s": 1e3}[m[2]]


def wrk(url: str, seconds: int, connections: int) -> dict[str, float]:
    """Requests/s and latency percentiles [ms] of one bounded wrk run."""
    exe = shutil.which("wrk")
    if exe is None:
        raise SystemExit("needs wrk (Debian: apt-get install wrk)")
    out = subprocess.run(
        [exe, "-t2", f"-c{connections}", f"-d{seconds}s", "--latency", url],
        capture_output=True,
        text=True,
        timeout=seconds + 30,
        check=True,
    ).stdout
    res: dict[str, float] = {"rps": float(re.search(r"Requests/sec:\s+([\d.]+)", out)[1])}  # type: ignore[index]
    for pct in ("50", "90", "99"):
        m = re.search(rf"^\s+{pct}%\s+(\S+)", out, re.M)
        res[f"p{pct}_ms"] = _ms(m[1]) if m else float("nan")
    errors = re.search(r"Non-2xx or 3xx responses:\s+(\d+)", out)
    res["non_2xx"] = float(errors[1]) if errors else 0.0
    return res


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="benchmarks.api_load", description=__doc__)
    p.add_argument("--quick", action="store_true", help="20 ships, 5 s per measurement")
    p.add_argument("--ships", type=int, default=None)
    p.add_argument("--seconds", type=int, default=None, help="per wrk run (default 20)")
    p.add_argument("--connections", type=int, default=32)
    p.add_argument("--steps-per-s", type=float, default=10.0, help="simulator speed")
    a = p.parse_args(argv)
    ships = a.ships or (20 if a.quick else 100)
    seconds = a.seconds or (5 if a.quick else 20)

    with tempfile.TemporaryDirectory() as tmp:
        hp, zp = free_port(), free_port()
        api = f"http://127.0.0.1:{hp}"
        logs = [open(Path(tmp) / n, "w") for n in ("service.log", "sim.log")]
        svc = subprocess.Popen(
            [sys.executable, "-m", "fdi_service", "--db", f"{tmp}/fdi.sqlite", "--http",
             f"127.0.0.1:{hp}", "--zenoh-listen", f"tcp/127.0.0.1:{zp}",
             "--calibration-steps", "500", "--warmup", "100"],
            stdout=logs[0], stderr=subprocess.STDOUT, env=ENV,
        )  # fmt: skip
        sim = None
        try:
            wait_http(f"{api}/api/v1/health")
            sim = subprocess.Popen(
                [sys.executable, "-m", "vessel_sim", "run", "--ships", str(ships), "--path",
                 "eight", "--speed", str(a.steps_per_s), "--zenoh-connect",
                 f"tcp/127.0.0.1:{zp}"],
                stdout=logs[1], stderr=subprocess.STDOUT, env=ENV,
            )  # fmt: skip
            t0 = time.monotonic()
            while True:
                fleets = httpx.get(f"{api}/api/v1/fleets", timeout=5).json()
                if fleets and fleets[0]["state"] == "monitoring" and fleets[0]["windows"] > 0:
                    break
                if time.monotonic() - t0 > 300:
                    raise RuntimeError("fleet not calibrated within 300 s")
                time.sleep(0.5)
            url = f"{api}/api/v1/fleets/default/filters"
            body = httpx.get(url, timeout=5).content
            before = httpx.get(f"{api}/api/v1/health", timeout=5).json()["ingest"]
            loaded = wrk(url, seconds, a.connections)
            after = httpx.get(f"{api}/api/v1/health", timeout=5).json()
            windows = httpx.get(f"{api}/api/v1/fleets", timeout=5).json()[0]["windows"]
        finally:
            for proc in (sim, svc):
                if proc is not None:
                    proc.terminate()
                    proc.wait(timeout=20)
            for f in logs:
                f.close()

        (Path(tmp) / "body.json").write_bytes(body)
        bp = free_port()
        bare = subprocess.Popen(
            [sys.executable, "-c", BARE_APP, str(bp), f"{tmp}/body.json"], env=ENV
        )
        try:
            wait_http(f"http://127.0.0.1:{bp}/filters")
            base = wrk(f"http://127.0.0.1:{bp}/filters", seconds, a.connections)
        finally:
            bare.terminate()
            bare.wait(timeout=20)

    ingest = after["ingest"]
    rate = ingest["samples_per_s"]
    print(f"GET /fleets/default/filters ({len(body)} B) under load: {ships} ships, "
          f"{a.steps_per_s:g} steps/s; wrk -t2 -c{a.connections} -d{seconds}s")  # fmt: skip
    print(f"  ingest during the run: {rate:,.0f} samples/s, queue depth "
          f"{ingest['queue_depth']}, dropped {ingest['dropped_total'] - before['dropped_total']}, "
          f"{windows} windows tested so far")  # fmt: skip
    row = "  {:<28} {:>10,.0f} req/s   p50 {:6.2f} ms   p90 {:6.2f} ms   p99 {:6.2f} ms"
    print(row.format("fleet-fdi (ingesting)", loaded["rps"], loaded["p50_ms"], loaded["p90_ms"],
                     loaded["p99_ms"]))  # fmt: skip
    print(row.format("bare FastAPI (baseline)", base["rps"], base["p50_ms"], base["p90_ms"],
                     base["p99_ms"]))  # fmt: skip
    print(f"  ratio to the baseline: {loaded['rps'] / base['rps']:.2f} (requests/s)")
    ok_rps, ok_p99 = loaded["rps"] >= 2000, loaded["p99_ms"] < 50
    print(f"  targets: >= 2,000 req/s {'met' if ok_rps else 'NOT met'}; "
          f"p99 < 50 ms {'met' if ok_p99 else 'NOT met'}")  # fmt: skip
    if loaded["non_2xx"]:
        raise SystemExit(f"{loaded['non_2xx']:.0f} requests failed")
    RESULTS.mkdir(exist_ok=True)
    out: dict[str, Any] = {
        "ships": ships,
        "steps_per_s": a.steps_per_s,
        "seconds": seconds,
        "connections": a.connections,
        "ingest_samples_per_s": rate,
        "loaded": loaded,
        "baseline": base,
    }
    name = "api_load_quick.json" if a.quick else "api_load.json"
    (RESULTS / name).write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
