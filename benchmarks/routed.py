"""Throughput over the simulated multi-host layout (issue 22): one process, then 2 shards and
their aggregator, each fed through two ``fdi-router`` routers, from the same traffic.

The layout is the failover drill's (:mod:`benchmarks.deployment`): a router per simulated
host on loopback, the second connected to the first, every process a Zenoh client of its
host's router. The publisher is this process, a client of router 0: it puts the fleet's
descriptors, then the encoded batches of :func:`benchmarks.sharding.traffic` on reliable,
blocking publishers (nothing is lost on the way; a monitor that falls behind holds the
publisher back through its bounded queue).

- **One process** (on host 1, so that every batch crosses both routers) takes whole batches.
- **2 shards** (shard 0 on host 0, shard 1 on host 1, the aggregator on host 0) take the
  batches cut in 2 slices (``--slices 2``): each shard receives its own ships only.

Each side: the reference steps, until the fleet is monitored (and, sharded, both shards
sum blocks with the aggregator's calibration); then the measured steps as fast as the
transport takes them. The figure is the measured steps' samples over the time from their
first put to the moment the monitors' own counters (``fdi_ingest_samples_total``) hold them
all. The routers' and the publisher's CPU time over that span is measured too: on one
machine they take a share of the same cores as the monitors, which separate hosts would not.
So are each service's CPU time, its system share and its minor page faults: a worker whose
heap goes back to the OS at every step shows there (:func:`fdi_service.ingest.tune_malloc`).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from fdi_service.schema import (
    decode_estimates,
    descriptor_key,
    encode_estimates,
    estimates_key,
    split_slices,
)
from fdi_service.zenoh_config import zenoh_config

from .deployment import KEY, _Proc, _stop_procs, _two_hosts, _until

__all__ = ["Routed", "RoutedSide", "routed"]

FLEET = "default"
#: the most seconds a side may take to calibrate, or to drain its measured steps
WAIT_S = 600.0
#: the most steps put ahead of the slowest counted monitor before it is ready
LEAD = 30
#: the fewest steps left to measure
MIN_MEASURED = 50
#: each step's (key, payload) puts
Steps = list[list[tuple[str, bytes]]]


@dataclass
class RoutedSide:
    """One side's figures: samples of the measured steps and the seconds they took [s], the
    rate [1/s], the messages the monitors dropped, and the CPU seconds of the routers and of
    the publisher (this process) over the measured span [s]."""

    steps: int
    samples: int
    seconds: float
    rate: float
    dropped: int
    routers_cpu_s: float
    publisher_cpu_s: float
    #: each service's CPU seconds over the span (a monitor that kept busy: about ``seconds``)
    services_cpu_s: dict[str, float] = field(default_factory=dict)
    #: each service's system (kernel) share of that CPU time [s]
    services_system_s: dict[str, float] = field(default_factory=dict)
    #: each service's minor page faults over the span (memory handed back to the OS and
    #: touched again: :func:`fdi_service.ingest.tune_malloc`)
    services_faults: dict[str, int] = field(default_factory=dict)


@dataclass
class Routed:
    ships: int
    single: RoutedSide
    sharded: RoutedSide
    ratio: float


def _usage(pid: int) -> tuple[float, float, int]:
    """A process's CPU time so far, its system share [s], and its minor page faults (/proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    tick = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / tick, int(fields[12]) / tick, int(fields[7])


def _cpu_s(pid: int) -> float:
    """A process's user + system CPU time so far [s]."""
    return _usage(pid)[0]


def _last_step(p: _Proc) -> int:
    """The fleet's last processed step at ``p`` (-1 before any)."""
    fleets = httpx.get(f"{p.api}/fleets", timeout=30).json()
    return int(fleets[0]["last_step"]) if fleets else -1


@contextlib.contextmanager
def _publisher(router: str, keys: list[str]) -> Iterator[tuple[Any, dict[str, Any]]]:
    """A client session on ``router`` and a reliable, blocking publisher per key."""
    import zenoh

    with zenoh.open(zenoh_config(connect=[router], mode="client")) as s:
        pubs = {
            k: s.declare_publisher(
                k,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            for k in keys
        }
        yield s, pubs


@dataclass
class _Layout:
    """One side: its processes (``start`` starts them into the list and returns the ones
    whose samples count) and when they are ready to be measured."""

    name: str
    start: Callable[[list[_Proc]], list[_Proc]]
    ready: Callable[[list[_Proc]], bool]


def _calibrate(
    lay: _Layout, procs: list[_Proc], counted: list[_Proc], steps: Steps, pubs: dict[str, Any],
    say: Callable[[str], None],
) -> int:  # fmt: skip
    """Put steps until ``lay`` is ready, never more than LEAD steps ahead of the counted
    monitors; the number of steps put."""
    k, t0, said = 0, time.monotonic(), 0
    while not lay.ready(procs):
        if k - min(_last_step(p) for p in counted) >= LEAD:
            time.sleep(0.1)
        else:
            for key, payload in steps[k]:
                pubs[key].put(payload)
            k += 1
        if k > len(steps) - MIN_MEASURED or time.monotonic() - t0 > WAIT_S:
            raise RuntimeError(f"{lay.name}: not ready after {k} steps")
        if time.monotonic() - t0 > 10 * (said + 1):
            said += 1
            say(f"  {lay.name}: {k} steps put, not yet ready")
    _until(procs, f"{lay.name}: the queued steps taken", lambda: all(
        p.ingest()["queue_depth"] == 0 for p in counted), 120)  # fmt: skip
    return k


def _side(
    work: Path, lay: _Layout, steps: Steps, descriptors: list[Any], router: str,
    routers: list[int], say: Callable[[str], None],
) -> RoutedSide:  # fmt: skip
    """Feed ``steps`` to the processes of ``lay`` (module docstring)."""
    procs: list[_Proc] = []
    try:
        counted = lay.start(procs)
        keys = sorted({k for s in steps for k, _ in s})
        with _publisher(router, keys) as (session, pubs):
            time.sleep(1.0)  # the routes of the monitors' subscriptions
            for d in descriptors:
                session.put(descriptor_key(FLEET, d.filter_id), d.model_dump_json())
            _until(procs, f"{lay.name}: the descriptors taken", lambda: all(
                FLEET in p.health()["fleets"] for p in procs), 60)  # fmt: skip
            k = _calibrate(lay, procs, counted, steps, pubs, say)
            measured = steps[k:]
            expected = sum(int(decode_estimates(pl).ship_ids.size) for s in measured for _, pl in s)
            base = sum(p.ingest()["samples_total"] for p in counted)
            cpu0 = sum(_cpu_s(r) for r in routers)
            own0 = {p.name: _usage(p.p.pid) for p in procs}
            say(f"  {lay.name}: {len(measured)} measured steps ...")
            pub0, t0 = time.process_time(), time.monotonic()
            for s in measured:
                for key, payload in s:
                    pubs[key].put(payload)
            pub_s = time.process_time() - pub0
            while sum(p.ingest()["samples_total"] for p in counted) - base < expected:
                if time.monotonic() - t0 > WAIT_S:
                    raise RuntimeError(f"{lay.name}: measured steps not processed in {WAIT_S} s")
                time.sleep(0.05)
            dt = time.monotonic() - t0
            routers_s = sum(_cpu_s(r) for r in routers) - cpu0
            own1 = {p.name: _usage(p.p.pid) for p in procs}
            dropped = sum(int(p.ingest()["dropped_total"]) for p in counted)
    finally:
        _stop_procs(procs)
    cpu, sys_s, faults = (
        {n: own1[n][i] - own0[n][i] for n in own0} for i in range(3)
    )  # fmt: skip
    return RoutedSide(
        len(measured), expected, dt, expected / dt, dropped, routers_s, pub_s,
        {n: round(v, 2) for n, v in cpu.items()}, {n: round(v, 2) for n, v in sys_s.items()},
        {n: int(v) for n, v in faults.items()},
    )  # fmt: skip


def _sliced(steps: list[list[bytes]], n: int) -> Steps:
    """Each step's batches as (key, payload): whole (``n`` 1) or cut in ``n`` slices."""
    out: Steps = []
    for s in steps:
        row = []
        for p in s:
            b = decode_estimates(p)
            if n == 1:
                row.append((estimates_key(FLEET, b.filter_id), p))
                continue
            for part in split_slices(b, n):
                key = estimates_key(FLEET, part.filter_id, part.slice_index, n)
                row.append((key, encode_estimates(part)))
        out.append(row)
    return out


def routed(
    steps: list[list[bytes]],
    descriptors: list[Any],
    options: list[str],
    say: Callable[[str], None] = print,
) -> Routed:
    """One process, then 2 shards and their aggregator, through two routers (module
    docstring); ``steps`` the encoded whole batches of each step, ``options`` the monitors'
    method options (``--window`` ...)."""
    ships = len({int(i) for p in steps[-1] for i in decode_estimates(p).ship_ids})
    with tempfile.TemporaryDirectory(prefix="fdi-routed-") as tmp:
        work = Path(tmp)
        (work / "cluster.key").write_text(KEY + "\n")
        eps, routers, hosts = _two_hosts(work)
        common = ("--cluster-key-file", str(work / "cluster.key"), *options)
        pids = [r.pid for r in routers]
        try:

            def one(procs: list[_Proc]) -> list[_Proc]:
                procs.append(_Proc(work, "single", *options, *hosts[1]))
                return procs

            def two(procs: list[_Proc]) -> list[_Proc]:
                for k in (0, 1):
                    procs.append(_Proc(work, f"shard{k}", "--shard", f"{k}/2", *common, *hosts[k]))
                procs.append(
                    _Proc(work, "aggregator", "--aggregate", "--shards", "2", *common, *hosts[0])
                )
                return procs[:2]

            def monitoring(procs: list[_Proc]) -> bool:
                fleets = httpx.get(f"{procs[0].api}/fleets", timeout=30).json()
                return bool(fleets) and fleets[0]["state"] == "monitoring"

            def summing(procs: list[_Proc]) -> bool:  # both shards hand out blocks
                return all(p.deployment()["partials_out"] > 0 for p in procs[:2])

            say("  one process on host 1, whole batches")
            lay = _Layout("one process", one, monitoring)
            single = _side(work, lay, _sliced(steps, 1), descriptors, eps[0], pids, say)
            say("  2 shards (hosts 0 and 1) and the aggregator (host 0), batches in 2 slices")
            lay = _Layout("2 shards", two, summing)
            sharded = _side(work, lay, _sliced(steps, 2), descriptors, eps[0], pids, say)
        finally:
            _stop_procs([], routers)
    return Routed(ships, single, sharded, sharded.rate / single.rate)
