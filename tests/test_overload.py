"""Overload: a burst at 3x the rate the service sustains, then recovery (issue 7).

The service runs with sliding windows (a report every 50 fused samples, i.e. every 2.5
steps of the 20-ship fleet), so that a modest fleet is enough to overload it, and with
``--queue-wait 0``: a message that finds the ingest queue full is dropped at once and
counted, instead of holding Zenoh back. The test
measures the sustainable rate from the service's own batch-handling histogram, publishes at
three times that rate for ``FDI_OVERLOAD_SECONDS`` (8 s here, 30 s for the long form:
``FDI_OVERLOAD_SECONDS=30 pytest tests/test_overload.py``), polling the API throughout, then
publishes at a third of the sustainable rate and checks that monitoring carried on.
"""

from __future__ import annotations

import os
import time
from collections import deque
from typing import Any

import httpx
import pytest

from clients.api_client import parse_metrics
from fdi_service.schema import descriptor_key, encode_estimates, estimates_key
from fdi_service.zenoh_config import zenoh_config
from vessel_sim.fleet import Fleet, FleetConfig

from .procs import start_service

pytestmark = [pytest.mark.zenoh, pytest.mark.e2e, pytest.mark.slow]

BURST_SECONDS = float(os.environ.get("FDI_OVERLOAD_SECONDS", "8"))
QUEUE = 200  # messages


def _metrics(api: str) -> dict[str, float]:
    return parse_metrics(httpx.get(f"{api}/metrics", timeout=10).text)


def _batch_seconds(m: dict[str, float]) -> tuple[float, float]:
    """Total handling time [s] and count of batches (both phases) from /metrics."""
    t = sum(v for k, v in m.items() if k.startswith("fdi_batch_seconds_sum"))
    n = sum(v for k, v in m.items() if k.startswith("fdi_batch_seconds_count"))
    return t, n


def test_burst_at_three_times_the_sustainable_rate(tmp_path):
    import zenoh

    svc = start_service(
        tmp_path,
        "--calibration-steps", "100", "--warmup", "20", "--window", "1000", "--stride", "50",
        "--queue-size", str(QUEUE), "--queue-wait", "0", "--log-level", "WARNING",
    )  # fmt: skip
    fleet = Fleet(FleetConfig(ships=20, seed=3))
    per_step = fleet.grid.n_cells
    try:
        with zenoh.open(zenoh_config(connect=[svc.endpoint])) as s:
            for d in fleet.descriptors():
                s.put(descriptor_key("default", d.filter_id), d.model_dump_json())
            pubs = [
                s.declare_publisher(estimates_key("default", l)) for l in range(per_step)
            ]  # default congestion control: a sensor stream, never held back by the service

            ready: deque[list[tuple[int, bytes]]] = deque()  # encoded steps not yet sent

            def simulate() -> list[tuple[int, bytes]]:
                return [(e.filter_id, encode_estimates(e)) for e in fleet.step().estimates]

            def next_step() -> list[tuple[int, bytes]]:
                return ready.popleft() if ready else simulate()

            def publish(steps: int, rate: float) -> None:
                t0 = time.perf_counter()
                for k in range(steps):
                    for l, payload in next_step():
                        pubs[l].put(payload)
                    lag = t0 + (k + 1) / rate - time.perf_counter()
                    if lag > 0:
                        time.sleep(lag)

            time.sleep(0.5)
            # calibrate at a gentle pace, then learn the sustainable rate while monitoring
            publish(140, 100.0)
            deadline = time.monotonic() + 60
            while svc.get("/fleets").json()[0]["state"] != "monitoring":
                assert time.monotonic() < deadline, "no calibration within 60 s"
                publish(5, 100.0)
            m0 = _metrics(svc.api)
            publish(150, 50.0)
            time.sleep(1.0)
            m1 = _metrics(svc.api)
            (t1, n1), (t0_, n0) = _batch_seconds(m1), _batch_seconds(m0)
            busy, batches = t1 - t0_, n1 - n0
            assert batches > 0
            sustainable = batches / busy / per_step  # steps/s the worker can handle
            windows_before = m1['fdi_windows_total{fleet="default"}']

            # the burst, with the API polled throughout; its steps are simulated and encoded
            # beforehand, so that the publisher's own work (the simulation takes ~1 ms a
            # step) cannot hold the offered rate below 3x on a machine of two busy cores
            rate = 3.0 * sustainable
            ready.extend([simulate() for _ in range(int(rate * BURST_SECONDS * 1.2) + 1)])
            polls: list[dict[str, Any]] = []
            t_end = time.perf_counter() + BURST_SECONDS
            sent = 0
            t0 = time.perf_counter()
            next_poll = t0
            while time.perf_counter() < t_end:
                for l, payload in next_step():
                    pubs[l].put(payload)
                sent += 1
                now = time.perf_counter()
                if now >= next_poll:
                    r = httpx.get(f"{svc.api}/api/v1/health", timeout=5)
                    polls.append(dict(r.json()["ingest"], seconds=time.perf_counter() - now))
                    next_poll = now + 0.5
                lag = t0 + sent / rate - time.perf_counter()
                if lag > 0:
                    time.sleep(lag)
            offered = sent / (time.perf_counter() - t0)
            deadline = time.monotonic() + 60
            while (m2 := _metrics(svc.api))["fdi_ingest_queue_depth"] > 0:
                assert time.monotonic() < deadline, "the queue did not drain within 60 s"
                time.sleep(0.2)

            # after the burst: a third of the sustainable rate
            publish(int(max(60, sustainable)), sustainable / 3)
            time.sleep(2.0)
            m3 = _metrics(svc.api)
            health = svc.get("/health").json()["ingest"]
    finally:
        svc.stop()

    key = 'fdi_ingest_dropped_total{reason="overload"}'
    print(
        f"sustainable {sustainable:.0f} steps/s; offered {offered:.0f} steps/s "
        f"({offered / sustainable:.1f}x) for {BURST_SECONDS:.0f} s; "
        f"overload drops {m2.get(key, 0):.0f}; "
        f"health answered in max {max(p['seconds'] for p in polls) * 1e3:.0f} ms"
    )
    assert offered > 2.7 * sustainable, "the publisher could not overload the service"
    # bounded: the queue never exceeded its bound, and the overflow was dropped and counted
    assert max(p["queue_depth"] for p in polls) <= QUEUE
    assert all(p["queue_bytes"] <= p["queue_bytes_capacity"] for p in polls)
    assert m2.get(key, 0) > 0
    assert health["dropped"].get("overload", 0) == m3[key]  # the same count in both places
    # the API answered every poll during the burst
    assert len(polls) >= BURST_SECONDS  # one every 0.5 s, allowing for slow answers
    # recovery: no new drops at a sustainable pace, the queue drained, windows went on
    assert m3[key] == m2[key]
    assert m3["fdi_ingest_queue_depth"] == 0
    assert m3['fdi_windows_total{fleet="default"}'] > m2['fdi_windows_total{fleet="default"}']
    assert m2['fdi_windows_total{fleet="default"}'] > windows_before
