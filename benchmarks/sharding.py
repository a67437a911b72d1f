"""Shards by ship, the aggregator and the hot standby (issue 22): what they cost and what a
kill -9 does, each beside the one-process baseline of the same run.

1. **Throughput** (compute, no transport): the seeded fleet's batches are made and encoded
   first; then one process monitors them all, and 2 shard processes monitor their ships at
   once (each decodes every batch with its keep mask, validates and monitors its own ships;
   a barrier starts their measured steps together), each side in processes forked for the
   round. samples/s = (filter, ship) samples of the measured steps / the time of the
   slowest shard (of the one process), each side's best of 5 rounds taken in turn (the
   machine's neighbours slow a run by 10-30 %), with each round's own ratio and their
   median beside it; target >= 1.8x the single process on 2 cores. Beside it, two figures
   that tell the software's part from the machine's: every round, a *parallel probe* (a
   pure-Python loop that touches no memory, alone and then 2 at once: what the machine
   gives perfectly parallel work; 1.2-2.0x a round in its runs on this machine), and once
   the one process and the 2 shards *interleaved* a step each in turn in one process, so
   that the host's changes of speed hit all three alike: the one process's time over the
   slower shard's is the shards' share of the work, what 2 hosts of their own give. The
   Zenoh side (every shard receives every batch) is not in this figure: see the failover
   run and the Deployment page. The same for larger fleets (``--fleets``, default 2,000
   ships): a step has a fixed cost (every batch decoded, the numpy calls per filter) that
   each shard pays whole, so the ratio grows with the ships per shard; and the stable hash
   need not split the ships evenly (each figure gives its split).
2. **Aggregator cost per window** against the number of shards (1, 2, 4, 8): the shards'
   partials of the measured steps are decoded and joined, and every window tested, in one
   process; the figure is its time per window over a shard's (the slowest one's) time per
   window; target < 5 % at 8 shards, so that shards on more hosts scale linearly.
   The same with the fleet growing with the shards (``--per-shard`` ships each, 1,250:
   10,000 ships on 8 shards, the coastline of issue 22): each shard as loaded as the
   others, which is how hosts are added.
3. **Throughput through two routers** (:mod:`benchmarks.routed`, ``--no-routed`` skips
   it): the same traffic fed over Zenoh, through the failover's two ``fdi-router`` routers,
   to one process (whole batches) and then to 2 shards and their aggregator (the batches
   in 2 slices); the routers' and the publisher's CPU time beside it.
4. **Failover**, as real processes on two simulated hosts: an ``fdi-router`` each (on
   loopback, the second connected to the first), every process a Zenoh *client* of its
   host's router, so that they meet only through the routers. Host 0: shard 0, the active
   aggregator, the simulator (d11 +1 % in filter 2); host 1: shard 1, the standby, the
   alarm listener. The active one
   is killed (-9) after its second window, a shard after three more windows. Figures: the
   windows between the kill and the takeover, alarms lost and put twice (target 0 and 0),
   whether the standby's reports are the active one's, the windows marked incomplete and
   how many of them said a filter was healthy (target 0).

    python -m benchmarks.sharding           # 1,000 ships x 4 filters, 600 measured steps;
                                            # then 2,000 ships (--fleets) for the throughput
    python -m benchmarks.sharding --quick   # 300 ships, 200 steps; the routed and failover
                                            # runs (CI)
"""

from __future__ import annotations

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import copy
import json
import multiprocessing
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fdi_service.cluster.partials import decode_partial, encode_partial
from fdi_service.cluster.shards import ShardSpec, shard_of
from fdi_service.cluster.signed import CalibrationMessage
from fdi_service.monitor import Monitor, MonitorConfig
from fdi_service.schema import (
    Diagnosis,
    FilterDescriptor,
    decode_estimates,
    encode_estimates,
    split_slices,
)
from vessel_sim.fleet import Fleet, FleetConfig

from .deployment import drill
from .routed import Routed, routed

RESULTS = Path(__file__).parent / "results"
BLOCK = 10
#: rounds of the one process and the 2 shards in turn; each side's best is its figure (a
#: round of 1,000 ships takes some 15 s, and 3 rounds left the ratio 0.1-0.2 apart from one
#: run to the next on this machine)
ROUNDS = 5


@dataclass
class Traffic:
    """Encoded batches per step, the descriptors, and the monitor's options."""

    steps: list[list[bytes]]
    descriptors: list[FilterDescriptor]
    cfg: MonitorConfig


def traffic(ships: int, steps: int, window: int) -> Traffic:
    """The seeded fleet on a 2 x 2 grid: a reference of 200 steps after 50 of warm-up."""
    fleet = Fleet(FleetConfig(ships=ships, rows=2, cols=2, seed=1))
    cfg = MonitorConfig(window=window, calibration_steps=200, warmup=50)
    out = []
    for k in range(steps):
        out.append([encode_estimates(b) for b in fleet.step().estimates])
        if (k + 1) % 200 == 0:
            print(f"  traffic: {k + 1}/{steps} steps", flush=True)
    return Traffic(out, fleet.descriptors(), cfg)


def _monitor(t: Traffic, **kw: Any) -> Monitor:
    m = Monitor(t.cfg, **kw)
    for d in t.descriptors:
        m.add_descriptor(d)
    return m


def calibrate(t: Traffic, n_shards: int) -> tuple[Monitor, CalibrationMessage, int]:
    """An aggregator calibrated on every ship: it, its calibration, the step after it."""
    agg = _monitor(t, aggregate=n_shards, block_steps=BLOCK)
    fm = agg.fleets["default"]
    for k, batches in enumerate(t.steps):
        for p in batches:
            agg.ingest(decode_estimates(p))
        if fm.phase == "monitoring":
            assert fm.aggregator is not None
            first = fm.last_processed // BLOCK + 2
            fm.aggregator.begin(first)
            fm.shards_alive(set(range(n_shards)))
            state = fm.export_state()
            return agg, CalibrationMessage("default", first, BLOCK, fm.cfg.as_dict(), state), k + 1
    raise RuntimeError("the aggregator did not calibrate: more steps are needed")


def _ready(t: Traffic, start: int, spec: ShardSpec | None = None, msg: Any = None) -> Monitor:
    """A monitor of every ship (of shard ``spec``'s, which then adopts calibration ``msg``)
    fed the steps before ``start``."""
    if spec is None:
        m = _monitor(t)
    else:
        m = _monitor(t, shard=spec, source=f"shard-{spec.index}")
    keep = None if spec is None else spec.mine
    for batches in t.steps[:start]:
        for p in batches:
            m.ingest(decode_estimates(p, keep))
    if spec is not None:
        fm = m.fleets["default"]
        assert fm.shard is not None
        fm.shard.adopt(fm, msg)
    return m


def single(t: Traffic, start: int) -> tuple[float, int, int]:
    """One process on every ship: seconds over the steps from ``start``, samples, windows."""
    m = _ready(t, start)
    n, windows = 0, 0
    t0 = time.perf_counter()
    for batches in t.steps[start:]:
        for p in batches:
            b = decode_estimates(p)
            n += b.ship_ids.size
            windows += len(m.ingest(b))
    return time.perf_counter() - t0, n, windows


def shard(
    t: Traffic, spec: ShardSpec, msg: CalibrationMessage, start: int, barrier: Any = None
) -> tuple[float, int, list[bytes]]:
    """Shard ``spec``: seconds over the steps from ``start``, its samples, its partials
    (``barrier``: waited for before the measured steps, so that shards run them at once)."""
    m = _ready(t, start, spec, msg)
    if barrier is not None:
        barrier.wait()
    n = 0
    t0 = time.perf_counter()
    for batches in t.steps[start:]:
        for p in batches:
            b = decode_estimates(p, spec.mine)
            n += b.ship_ids.size
            m.ingest(b)
    dt = time.perf_counter() - t0
    shard_state = m.fleets["default"].shard
    assert shard_state is not None
    return dt, n, [encode_partial(p) for p in shard_state.take()]


def interleaved(t: Traffic, msg: CalibrationMessage, start: int) -> tuple[float, float, float]:
    """The one process and the 2 shards in one process, a step each in turn (the order
    reversed every other step): seconds of each over the steps from ``start``.

    The three see the same moments of the machine, so the host's changes of speed, which
    move a side's time by 10-40 % from one round to the next here, hit all three alike.
    The one process's time over the slower shard's is the shards' share of the work: what
    2 shards on 2 hosts of their own would give, where no core is shared. Like
    :func:`shard`, a shard's partials are taken after its steps, not timed."""
    specs: list[ShardSpec | None] = [None, ShardSpec(0, 2), ShardSpec(1, 2)]
    monitors = [_ready(t, start, sp, msg) for sp in specs]
    keeps = [None if sp is None else sp.mine for sp in specs]
    took = [0.0, 0.0, 0.0]
    for k, batches in enumerate(t.steps[start:]):
        for i in (0, 1, 2) if k % 2 == 0 else (2, 1, 0):
            t0 = time.perf_counter()
            for p in batches:
                monitors[i].ingest(decode_estimates(p, keeps[i]))
            took[i] += time.perf_counter() - t0
    return took[0], took[1], took[2]


#: iterations of the parallel probe's loop (some 0.5 s on this machine)
PROBE = 8_000_000


def probe() -> float:
    """Seconds of a pure-Python loop that touches no memory and shares nothing: work that
    2 cores run twice as fast as one, if the machine gives them whole (waits for
    ``_BARRIER`` first, where set)."""
    if _BARRIER is not None:
        _BARRIER.wait()
    t0 = time.perf_counter()
    total = 0
    for i in range(PROBE):
        total += i
    return time.perf_counter() - t0


def _probe_job(_: int) -> float:
    return probe()


def _interleaved_job(args: tuple[CalibrationMessage, int]) -> tuple[float, float, float]:
    assert _T is not None
    return interleaved(_T, *args)


_T: Traffic | None = None  # the traffic the forked workers read
_BARRIER: Any = None  # shared by the 2 processes that _at_once runs


def _shard_job(args: tuple[ShardSpec, CalibrationMessage, int]) -> tuple[float, int, list[bytes]]:
    assert _T is not None
    return shard(_T, *args, barrier=_BARRIER)


def _single_job(start: int) -> tuple[float, int, int]:
    assert _T is not None
    return single(_T, start)


def _at_once(ctx: Any, job: Callable[[Any], Any], args: list[Any]) -> list[Any]:
    """``job`` on each of the 2 ``args`` in 2 processes forked with ``_BARRIER`` set, which
    the job waits for, so that both start their measured work at once."""
    global _BARRIER
    _BARRIER = ctx.Barrier(2)
    try:
        with ctx.Pool(2) as pool:
            return pool.map(job, args)
    finally:
        _BARRIER = None


@dataclass
class Throughput:
    single_rate: float
    sharded_rate: float
    ratio: float
    single_s: float
    sharded_wall_s: float
    samples: int
    #: each shard's own monitoring time in the run of both at once [s]
    shard_s: list[float] = field(default_factory=list)
    #: shard 0's time alone, the other core idle [s]
    shard_alone_s: float = 0.0
    #: the fleet's ships, and each shard's (by the stable hash)
    ships: int = 0
    shard_ships: list[int] = field(default_factory=list)
    #: every round's time of the one process, and of the 2 shards at once (the slower) [s]
    single_rounds_s: list[float] = field(default_factory=list)
    sharded_rounds_s: list[float] = field(default_factory=list)
    #: each round's own ratio (its one process against its 2 shards), and their median
    round_ratios: list[float] = field(default_factory=list)
    median_ratio: float = 0.0
    #: :func:`interleaved`: the one process's, shard 0's and shard 1's seconds, a step each
    #: in turn in one process, and the one process's over the slower shard's
    interleaved_s: list[float] = field(default_factory=list)
    work_ratio: float = 0.0
    #: the parallel probe every round: 2 x its time alone over its time 2 at once (what the
    #: machine gives perfectly parallel work at that moment), and their median
    ceiling_rounds: list[float] = field(default_factory=list)
    ceiling_median: float = 0.0
    #: estimate bytes per step a shard receives: whole batches (every shard all of them),
    #: and each shard's slice when the publisher cuts them in 2 (``--slices 2``) [B]
    whole_bytes_per_step: float = 0.0
    slice_bytes_per_step: list[float] = field(default_factory=list)


@dataclass
class AggregatorCost:
    shards: int
    windows: int
    aggregator_ms: float  # per window
    shard_ms: float  # per window, the slowest shard
    ratio: float


def throughput(t: Traffic) -> tuple[Throughput, list[AggregatorCost]]:
    """The throughput of 1 and 2 shards on ``t``, and the aggregator's cost per window."""
    ctx = multiprocessing.get_context("fork")
    tp, agg0, msg, start = rates(t, ctx)
    costs = []
    for n in (1, 2, 4, 8):
        print(f"  aggregator of {n} shard(s) ...", flush=True)
        agg, msg_n, _ = calibrate(t, n) if n != 2 else (copy.deepcopy(agg0), msg, start)
        costs.append(aggregator_cost(agg, msg_n, start, n, ctx))
    return tp, costs


def rates(
    t: Traffic, ctx: Any, rounds: int = ROUNDS
) -> tuple[Throughput, Monitor, CalibrationMessage, int]:
    """The parallel probe, one process, then 2 shards at once, ``rounds`` times in turn,
    then shard 0 alone and the three interleaved (:func:`interleaved`), on ``t``'s
    measured steps; the aggregator calibrated for 2 shards, its calibration and the
    first measured step. Each side's figure is its best round: the machine's neighbours
    slow a run by 10-30 %, and taking turns gives both sides the same chances. The one
    process runs in a process forked for the round, as each shard does, so that both sides
    start from the same state of memory (the one process used to run in the benchmark's
    own, beside the traffic it made)."""
    global _T
    _T = t
    agg0, msg, start = calibrate(t, 2)
    singles: list[float] = []
    runs: list[list[float]] = []
    n_single = n_sharded = 0
    ceilings: list[float] = []
    for i in range(rounds):
        print(f"  round {i + 1}/{rounds}: the parallel probe alone, then 2 at once ...", flush=True)
        with ctx.Pool(1) as pool:
            alone_probe = pool.apply(_probe_job, (0,))
        both = _at_once(ctx, _probe_job, [0, 1])
        ceilings.append(2 * alone_probe / max(both))
        print(f"  round {i + 1}/{rounds}: one process ...", flush=True)
        with ctx.Pool(1) as pool:
            s_single, n_single, _ = pool.apply(_single_job, (start,))
        singles.append(s_single)
        print(f"  round {i + 1}/{rounds}: 2 shards in 2 processes at once ...", flush=True)
        res = _at_once(ctx, _shard_job, [(ShardSpec(j, 2), msg, start) for j in (0, 1)])
        runs.append([r[0] for r in res])  # both from the barrier on
        n_sharded = sum(r[1] for r in res)
    best = min(range(rounds), key=lambda i: max(runs[i]))
    wall, s_single = max(runs[best]), min(singles)
    print("  shard 0 alone ...", flush=True)
    with ctx.Pool(1) as pool:
        alone = pool.apply(_shard_job, ((ShardSpec(0, 2), msg, start),))[0]
    print("  the one process and the 2 shards a step each in turn, in one process ...", flush=True)
    with ctx.Pool(1) as pool:
        inter = pool.apply(_interleaved_job, ((msg, start),))
    own = [a / max(r) for a, r in zip(singles, runs, strict=True)]  # each round's ratio
    ids = np.unique(np.concatenate([decode_estimates(p).ship_ids for p in t.steps[start]]))
    whole, per_slice = slice_bytes(t, start)
    tp = Throughput(
        single_rate=n_single / s_single,
        sharded_rate=n_sharded / wall,
        ratio=(n_sharded / wall) / (n_single / s_single),
        single_s=s_single,
        sharded_wall_s=wall,
        samples=n_single,
        shard_s=runs[best],
        shard_alone_s=alone,
        single_rounds_s=singles,
        sharded_rounds_s=[max(r) for r in runs],
        round_ratios=own,
        median_ratio=float(np.median(own)),
        ships=int(ids.size),
        shard_ships=np.bincount(shard_of(ids, 2), minlength=2).tolist(),
        interleaved_s=list(inter),
        work_ratio=inter[0] / max(inter[1:]),
        ceiling_rounds=ceilings,
        ceiling_median=float(np.median(ceilings)),
        whole_bytes_per_step=whole,
        slice_bytes_per_step=per_slice,
    )
    return tp, agg0, msg, start


def slice_bytes(t: Traffic, start: int, slices: int = 2) -> tuple[float, list[float]]:
    """The estimate bytes per step from ``start``: of the whole batches, and of each slice
    when every batch is cut in ``slices`` (what shard K of ``slices`` then receives) [B]."""
    steps = t.steps[start:]
    whole = sum(len(p) for b in steps for p in b) / len(steps)
    per = np.zeros(slices)
    for b in steps:
        for p in b:
            for part in split_slices(decode_estimates(p), slices):
                per[part.slice_index] += len(encode_estimates(part))
    return whole, (per / len(steps)).tolist()


def aggregator_cost(
    agg: Monitor, msg: CalibrationMessage, start: int, n: int, ctx: Any
) -> AggregatorCost:
    """Shards 0 .. n-1 of ``_T`` (two at a time) from ``start``, then their partials joined and
    tested by the calibrated aggregator ``agg``: its time per window and the slowest
    shard's."""
    with ctx.Pool(2) as pool:
        res = pool.map(_shard_job, [(ShardSpec(j, n), msg, start) for j in range(n)])
    fm = agg.fleets["default"]
    parts = sorted((p for r in res for p in r[2]), key=lambda b: (decode_partial(b).block, len(b)))
    t0 = time.perf_counter()
    out: list[Diagnosis] = []
    for blob in parts:
        out += fm.take_partial(decode_partial(blob))
    dt = time.perf_counter() - t0
    windows = max(len(out), 1)
    slowest = max(r[0] for r in res)
    return AggregatorCost(n, len(out), 1e3 * dt / windows, 1e3 * slowest / windows, dt / slowest)


def coastline(per_shard: int, counts: tuple[int, ...], steps: int) -> list[AggregatorCost]:
    """The aggregator's cost per window when the fleet grows with the shards, ``per_shard``
    ships each (a coastline's hosts, each loaded alike): the fleet of N shards is the ships
    of the largest one whose hash modulo max(counts) is below N, windows of ~20 steps."""
    global _T
    top = max(counts)
    full = traffic(per_shard * top, steps, window=20 * per_shard * top)
    ctx = multiprocessing.get_context("fork")
    out = []
    for n in counts:
        print(f"  {n} shard(s) of {per_shard} ships ...", flush=True)

        def keep(ids: Any, n: int = n) -> Any:
            return shard_of(ids, top) < n

        sub = [[encode_estimates(decode_estimates(p, keep)) for p in b] for b in full.steps]
        cfg = MonitorConfig(window=20 * per_shard * n, calibration_steps=200, warmup=50)
        _T = Traffic(sub, full.descriptors, cfg)
        agg, msg, start = calibrate(_T, n)
        out.append(aggregator_cost(agg, msg, start, n, ctx))
    _T = None
    return out


# ---------------------------------------------------------------- failover, as processes
@dataclass
class Failover:
    takeover_windows: int  # windows the standby closed between the kill and its takeover
    takeover_s: float
    alarms_expected: int
    alarms_lost: int
    alarms_twice: int
    reports_identical: bool
    windows_compared: int
    isolated_after_onset: bool
    incomplete_windows: int
    incomplete_said_healthy: int
    #: estimate bytes shard 0, shard 1 and the standby received, and the whole stream [B]
    received_bytes: dict[str, int] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def failover(steps: int = 3900, onset: float = 2100.0, speed: float = 40.0) -> Failover:
    """The run of the module docstring's point 3 (:func:`benchmarks.deployment.drill`: 8
    ships, the eight path, d11 +1 %), summed up."""
    with tempfile.TemporaryDirectory() as tmp:
        run = drill(Path(tmp), steps=steps, onset=onset, speed=speed)
    ids, gone, after = run.ids, run.incomplete, run.after_onset
    return Failover(
        takeover_windows=run.windows_at_takeover - run.windows_at_kill,
        takeover_s=run.takeover_s,
        alarms_expected=len(run.expected),
        alarms_lost=len(run.expected - set(ids)),
        alarms_twice=len(ids) - len(set(ids)),
        reports_identical=[a.model_dump() for a in run.active]
        == [b.model_dump() for b in run.standby[: len(run.active)]],
        windows_compared=len(run.active),
        isolated_after_onset=bool(after) and all(r.isolated[:1] == [2] for r in after),
        incomplete_windows=len(gone),
        incomplete_said_healthy=sum("healthy" in r.status.values() for r in gone),
        received_bytes=run.received_bytes,
        notes=run.notes,
    )


def larger_fleets(fleets: list[int], measured: int) -> list[Throughput]:
    """The throughput alone (:func:`rates`) of each fleet of ``fleets`` ships, said as it
    comes."""
    out = []
    for n in fleets:
        print(f"throughput of {n:,} ships x 4 filters, {measured} steps measured", flush=True)
        big, *_ = rates(
            traffic(n, 260 + measured, window=20 * n), multiprocessing.get_context("fork")
        )
        out.append(big)
        print(
            f"  {n:,} ships: one process {big.single_rate:,.0f} samples/s; 2 shards "
            f"{big.sharded_rate:,.0f} samples/s = {big.ratio:.2f}x; ships per shard "
            f"{big.shard_ships}; one process {big.single_s:.1f} s, each shard "
            + ", ".join(f"{x:.1f}" for x in big.shard_s)
            + f" s at once; {_spread(big)}",
            flush=True,
        )
    return out


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="benchmarks.sharding", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="300 ships, 200 steps measured (CI)")
    ap.add_argument("--no-failover", action="store_true", help="skip the process run")
    ap.add_argument("--failover-only", action="store_true", help="only the process run")
    ap.add_argument(
        "--no-routed", action="store_true", help="skip the throughput through two routers"
    )
    ap.add_argument(
        "--routed-only",
        action="store_true",
        help="only the throughput through two routers (results/sharding_routed.json)",
    )
    ap.add_argument(
        "--per-shard",
        type=int,
        default=None,
        metavar="SHIPS",
        help="ships per shard of the coastline run (default 1,250: 10,000 ships on 8 "
        "shards; --quick 40; 0 skips it)",
    )
    ap.add_argument(
        "--fleets",
        default=None,
        metavar="SHIPS,...",
        help="larger fleets whose throughput alone is measured too (default 2000; --quick "
        "none; '' none)",
    )
    return ap


def _say_throughput(tp: Throughput) -> None:
    """Print the throughput figures of :func:`rates`."""
    shards_s = ", ".join(f"{x:.1f}" for x in tp.shard_s)
    print(
        f"throughput: one process {tp.single_rate:,.0f} samples/s; 2 shards "
        f"{tp.sharded_rate:,.0f} samples/s = {tp.ratio:.2f}x (target >= 1.8x on 2 cores); "
        f"one process {tp.single_s:.1f} s, each shard {shards_s} s at once, shard 0 alone "
        f"{tp.shard_alone_s:.1f} s"
    )
    print(f"  ships per shard (the stable hash): {tp.shard_ships}")
    print(
        f"  estimate bytes per step each shard receives: whole batches "
        f"{tp.whole_bytes_per_step / 1e3:,.0f} kB; cut in 2 slices (--slices 2) "
        + " / ".join(f"{x / 1e3:,.0f}" for x in tp.slice_bytes_per_step)
        + " kB"
    )
    print(
        "  every round, one process / 2 shards [s]: "
        + ", ".join(
            f"{a:.1f} / {b:.1f}"
            for a, b in zip(tp.single_rounds_s, tp.sharded_rounds_s, strict=True)
        )
        + f"; {_spread(tp)}"
    )


def _spread(tp: Throughput) -> str:
    """The range of the rounds' own ratios of ``tp``, and their median; the parallel
    probe's, and the shards' share of the work (:func:`interleaved`)."""
    lo, hi = min(tp.round_ratios), max(tp.round_ratios)
    c = tp.ceiling_rounds
    return (
        f"each round's own ratio {lo:.2f}-{hi:.2f}x, median {tp.median_ratio:.2f}x; the "
        f"parallel probe's {min(c):.2f}-{max(c):.2f}x, median {tp.ceiling_median:.2f}x; "
        f"interleaved in one process, the one process {tp.interleaved_s[0]:.1f} s against "
        f"the shards' {tp.interleaved_s[1]:.1f} and {tp.interleaved_s[2]:.1f} s: "
        f"{tp.work_ratio:.2f}x (2 hosts of their own)"
    )


def _options(cfg: MonitorConfig) -> list[str]:
    """The ``fdi-service`` options of the monitors' method options ``cfg``."""
    return [
        "--window", str(cfg.window), "--calibration-steps", str(cfg.calibration_steps),
        "--warmup", str(cfg.warmup), "--partial-steps", str(BLOCK),
    ]  # fmt: skip


def _say_routed(r: Routed) -> None:
    """Print the figures of :func:`benchmarks.routed.routed`."""
    for name, s in (("one process", r.single), ("2 shards", r.sharded)):
        print(
            f"  {name}: {s.rate:,.0f} samples/s ({s.samples:,} samples of {s.steps} steps in "
            f"{s.seconds:.1f} s; {s.dropped} dropped); the routers' CPU {s.routers_cpu_s:.1f} s, "
            f"the publisher's {s.publisher_cpu_s:.1f} s"
        )
        for who, cpu in s.services_cpu_s.items():
            print(
                f"    {who}: CPU {cpu:.1f} s ({s.services_system_s.get(who, 0.0):.2f} s system), "
                f"{s.services_faults.get(who, 0) / s.steps:,.0f} page faults a step"
            )
    print(f"  through the routers, 2 shards = {r.ratio:.2f}x one process")


def _say_failover(fo: Failover) -> None:
    """Print the figures of :func:`failover`."""
    print(
        f"failover: takeover {fo.takeover_s:.1f} s after the kill, "
        f"{fo.takeover_windows} window(s) closed before it; alarms {fo.alarms_expected} "
        f"expected, {fo.alarms_lost} lost, {fo.alarms_twice} twice; the standby's reports "
        f"{'are' if fo.reports_identical else 'are NOT'} the active one's "
        f"({fo.windows_compared} windows); d11 isolated after the onset: "
        f"{fo.isolated_after_onset}; shard killed: {fo.incomplete_windows} incomplete "
        f"windows, {fo.incomplete_said_healthy} of them said healthy"
    )
    got = fo.received_bytes
    if got.get("stream"):
        print(
            "  estimate bytes received (whole batches), against the stream's "
            f"{got['stream'] / 1e6:.2f} MB: "
            + ", ".join(
                f"{k} {100 * v / got['stream']:.0f} %" for k, v in got.items() if k != "stream"
            )
        )


def _routed(t: Traffic) -> Routed:
    """:func:`benchmarks.routed.routed` on ``t``, its figures printed."""
    print("throughput through two routers (the failover's layout), over Zenoh:")
    rt = routed(t.steps, t.descriptors, _options(t.cfg))
    _say_routed(rt)
    return rt


def _routed_only(ships: int, measured: int, quick: bool) -> int:
    """``--routed-only``: the traffic, then :func:`benchmarks.routed.routed` alone."""
    rt = _routed(traffic(ships, 260 + measured, window=20 * ships))
    RESULTS.mkdir(exist_ok=True)
    name = "sharding_routed_quick.json" if quick else "sharding_routed.json"
    body = {"ships": ships, "measured_steps": measured, "routed": asdict(rt)}
    (RESULTS / name).write_text(json.dumps(body, indent=2) + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = _parser()
    a = ap.parse_args(argv)
    ships, measured = (300, 200) if a.quick else (1000, 600)
    spec = a.fleets if a.fleets is not None else ("" if a.quick else "2000")
    try:
        fleets = [int(x) for x in spec.split(",") if x.strip()]
    except ValueError:
        ap.error(f"--fleets: {spec!r} is not a comma-separated list of ship counts")
    per_shard = a.per_shard if a.per_shard is not None else (40 if a.quick else 1250)
    print(f"sharding: {ships} ships x 4 filters, {measured} steps measured", flush=True)
    if a.routed_only:
        return _routed_only(ships, measured, a.quick)
    tp: Throughput | None = None
    costs: list[AggregatorCost] = []
    rt: Routed | None = None
    if not a.failover_only:
        t = traffic(ships, 260 + measured, window=20 * ships)
        tp, costs = throughput(t)
        _say_throughput(tp)
        print("aggregator per window against shards (target < 5 % of a shard's at 8):")
        for c in costs:
            print(
                f"  {c.shards} shard(s): aggregator {c.aggregator_ms:7.2f} ms, slowest shard "
                f"{c.shard_ms:8.2f} ms per window ({c.windows} windows): {100 * c.ratio:5.1f} %"
            )
        if not a.no_routed:
            rt = _routed(t)
    larger = [] if a.failover_only else larger_fleets(fleets, measured)
    coast: list[AggregatorCost] = []
    if not a.failover_only and per_shard > 0:
        print(f"coastline: shards of {per_shard} ships each, the fleet growing with them")
        coast = coastline(per_shard, (1, 2, 4, 8), 460)
        print("aggregator per window, each shard as loaded (the fleet grows with the shards):")
    for c in coast:
        print(
            f"  {c.shards} shard(s), {c.shards * per_shard:,} ships: aggregator "
            f"{c.aggregator_ms:7.2f} ms, slowest shard {c.shard_ms:8.2f} ms per window "
            f"({c.windows} windows): {100 * c.ratio:5.1f} %"
        )
    fo = None
    if not a.no_failover:
        print(
            "failover: 2 shards, an active aggregator and a standby on two simulated hosts "
            "(a router each; every process a client of its host's router)",
            flush=True,
        )
        fo = failover()
        _say_failover(fo)
    RESULTS.mkdir(exist_ok=True)
    name = "sharding_quick.json" if a.quick else "sharding.json"
    if a.failover_only or a.no_failover:
        name = name.replace(".json", "_part.json")  # a part: the full file keeps both
    body = {
        "ships": ships,
        "measured_steps": measured,
        "throughput": None if tp is None else asdict(tp),
        "throughput_fleets": [asdict(x) for x in larger],
        "aggregator": [asdict(c) for c in costs],
        "coastline_per_shard": per_shard,
        "coastline": [asdict(c) for c in coast],
        "failover": None if fo is None else asdict(fo),
        "routed": None if rt is None else asdict(rt),
    }
    (RESULTS / name).write_text(json.dumps(body, indent=2) + "\n")
    ok = fo is None or (
        fo.alarms_lost == 0 and fo.alarms_twice == 0 and fo.reports_identical
        and fo.incomplete_said_healthy == 0 and fo.incomplete_windows > 0
    )  # fmt: skip
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
