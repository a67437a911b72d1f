"""Shards by ship and an aggregator of their partial sums, in-process (no transport): the
seeded ship fleet through one process, through 1 shard + aggregator and through 2 shards +
aggregator. Disjoint ship sets add: 1 and 2 shards give the same statistics to rounding, and
both isolate the d11 fault as the single process does."""

from __future__ import annotations

import time

import numpy as np
import pytest

from fdi_service.cluster.joiner import BlockJoiner
from fdi_service.cluster.partials import (
    Partial,
    PartialError,
    decode_partial,
    encode_partial,
)
from fdi_service.cluster.shards import ShardSpec, shard_of
from fdi_service.cluster.signed import CalibrationMessage, SignatureError, sign, verify
from fdi_service.deployment import Deployment, Role
from fdi_service.monitor import Monitor, MonitorConfig
from fdi_service.monitor.alignment import Rejected
from fdi_service.monitor.sums import TrackCounts, WindowSums
from fdi_service.runtime import ServiceRuntime
from fdi_service.schema import (
    Diagnosis,
    FaultCommand,
    encode_estimates,
    estimates_key,
    split_slices,
)
from fdi_service.store import ReportStore
from vessel_sim.fleet import Fleet, FleetConfig

KEY = b"a test key of at least sixteen bytes"
BLOCK = 10
CFG = MonitorConfig(window=1000, calibration_steps=800, warmup=300)


def _sharded(
    counts: tuple[int, ...], steps: int, fault_at: float | None = 1300.0, slices: int = 1
) -> tuple[list[Diagnosis], dict[int, list[Diagnosis]]]:
    """On one run: the single process's diagnoses, and those of n shards + aggregator for
    each n in ``counts``. With ``slices`` > 1 the batches come cut in that many slices, in
    reverse order: the single process and the aggregators take every slice, a shard the
    slices its subscription gives it (slice K of N, when N is the slice count)."""
    fleet = Fleet(FleetConfig(ships=8, path="eight", seed=5))
    if fault_at is not None:
        fleet.inject(FaultCommand(filter_id=2, param="d11", change=0.02, at=fault_at))
    single = Monitor(CFG)
    aggs = {n: Monitor(CFG, aggregate=n, block_steps=BLOCK) for n in counts}
    specs = {n: [ShardSpec(j, n) for j in range(n)] for n in counts}
    shards = {
        n: [Monitor(CFG, shard=s, source=f"shard-{s.index}") for s in specs[n]] for n in counts
    }
    for m in [single, *aggs.values(), *(m for n in counts for m in shards[n])]:
        for d in fleet.descriptors():
            m.add_descriptor(d)
    one: list[Diagnosis] = []
    out: dict[int, list[Diagnosis]] = {n: [] for n in counts}
    sent: set[int] = set()
    for _ in range(steps):
        for whole in fleet.step().estimates:
            for e in split_slices(whole, slices)[::-1]:
                one += single.ingest(e)
                for n in counts:
                    aggs[n].ingest(e)
                    for s, m in zip(specs[n], shards[n], strict=True):
                        if slices == 1:
                            m.ingest(s.take(e))
                        elif s.takes_slice(e.slice_index, e.slice_count):
                            m.ingest(e)
        for n in counts:
            afm = aggs[n].fleets["default"]
            if afm.phase == "monitoring" and n not in sent:
                assert afm.aggregator is not None
                first = afm.last_processed // BLOCK + 2
                afm.aggregator.begin(first)
                afm.shards_alive(set(range(n)))  # their liveliness tokens, in a deployment
                msg = verify(KEY, sign(KEY, CalibrationMessage(
                    "default", first, BLOCK, afm.cfg.as_dict(), afm.export_state())))  # fmt: skip
                for m in shards[n]:
                    fm = m.fleets["default"]
                    assert fm.shard is not None and fm.shard.adopt(fm, msg)
                sent.add(n)
            for m in shards[n]:
                fm = m.fleets["default"]
                assert fm.shard is not None
                for p in fm.shard.take():
                    out[n] += afm.take_partial(decode_partial(encode_partial(p)))
    return one, out


@pytest.fixture(scope="module")
def runs() -> tuple[list[Diagnosis], dict[int, list[Diagnosis]]]:
    """One fleet run: the single process, 1 shard + aggregator, 2 shards + aggregator."""
    return _sharded((1, 2), 1800)


def _same_windows(a: list[Diagnosis], b: list[Diagnosis], rel: float = 1e-6) -> None:
    """The same windows, statistics to ``rel``, and the same decisions."""
    assert len(a) == len(b) >= 4
    for x, y in zip(a, b, strict=True):
        assert (x.window_index, x.step_end, x.n_samples) == (
            y.window_index,
            y.step_end,
            y.n_samples,
        )
        assert [r.statistic for r in x.bank] == pytest.approx(
            [r.statistic for r in y.bank], rel=rel
        )
        assert [r.statistic for r in x.physical] == pytest.approx(
            [r.statistic for r in y.physical], rel=rel, abs=1e-9
        )
        assert x.global_ is not None and y.global_ is not None
        assert x.global_.statistic == pytest.approx(y.global_.statistic, rel=rel)
        assert x.isolated == y.isolated and x.status == y.status


def test_two_shards_add_up_to_one(runs):
    _same_windows(runs[1][1], runs[1][2], rel=1e-8)


def test_the_shards_isolate_the_fault_as_one_process_does(runs):
    single, two = runs[0], runs[1][2]
    for diags in (single, two):
        before = [d for d in diags if d.window_end < 1300]
        after = [d for d in diags if d.window_start >= 1300]
        assert before and not any(d.alarm for d in before)
        assert after and all(d.isolated[:1] == [2] for d in after)
    # windows close on block boundaries, so they are not the single process's windows,
    # at least N samples pooled over ships, and less than N and one block (8 ships x 10)
    assert {d.n_samples for d in single} == {CFG.window}
    assert all(CFG.window <= d.n_samples < CFG.window + 8 * BLOCK for d in two)


def test_sliced_batches_give_the_windows_of_whole_ones(runs):
    """Batches cut in 2 slices (schema version 4): the single process merges them and
    gives the windows of whole batches; each of 2 shards takes its own slice only (what
    its subscription to slice K of 2 brings) and the aggregator's windows are those of the
    shards that masked whole batches."""
    one, by_count = _sharded((2,), 1800, slices=2)
    _same_windows(one, runs[0])
    _same_windows(by_count[2], runs[1][2])


def test_a_missing_slice_and_a_foreign_one():
    """A step whose slice never comes is processed at the delay with the slices that came
    (counted partial); a shard refuses a slice of another shard's ships; an aggregator of 2
    says once per filter that batches cut 3 ways reach none of its shards."""
    fleet = Fleet(FleetConfig(ships=8, path="eight", seed=5))
    m = Monitor(CFG)
    for d in fleet.descriptors():
        m.add_descriptor(d)
    fm = m.fleets["default"]
    lost = None
    for k in range(20):
        for whole in fleet.step().estimates:
            for e in split_slices(whole, 3):
                if k == 5 and whole.filter_id == 1 and e.slice_index == 2:
                    lost = e
                    continue
                m.ingest(e)
    assert lost is not None and lost.ship_ids.size > 0
    assert fm.aligner.partial == 1 and not fm.aligner.parts
    assert fm.last_processed >= 5 + CFG.max_delay_steps
    shard = Monitor(CFG, shard=ShardSpec(0, 3))
    agg = Monitor(CFG, aggregate=2, block_steps=BLOCK)
    for d in fleet.descriptors():
        shard.add_descriptor(d)
        agg.add_descriptor(d)
    parts = split_slices(fleet.step().estimates[0], 3)
    with pytest.raises(Rejected) as e:
        shard.ingest(parts[1])
    assert e.value.reason == "other_slice"
    shard.ingest(parts[0])
    with pytest.raises(Rejected) as e:
        shard.ingest(parts[0])
    assert e.value.reason == "duplicate"
    for p in parts:
        agg.ingest(p)
    afm = agg.fleets["default"]
    assert [n.kind for n in afm.notices] == ["slices_mismatch"]
    assert "publish with --slices 2" in afm.notices[0].summary
    assert afm.slices_mismatch == {parts[0].filter_id: 3}
    afm.note_slicing(parts[0].filter_id, 2)  # the publisher now cuts them 2 ways: cleared
    assert afm.slices_mismatch == {} and len(afm.notices) == 1


def _until(ok, what: str, timeout: float = 120.0) -> None:
    """Wait for the runtime's worker (bounded: a count it reaches, not a time)."""
    deadline = time.monotonic() + timeout
    while not ok():
        assert time.monotonic() < deadline, what
        time.sleep(0.02)


def test_an_aggregator_leaves_the_stream_to_its_shards_once_calibrated(tmp_path):
    """The runtime of an aggregator of 2 (no transport: its subscription is a callback)
    receives the batches until its fleet is calibrated, then asks for none; batches cut 3
    ways, which its shards do not take, make it watch again (a /health problem) until they
    come in 2 slices."""
    fleet = Fleet(FleetConfig(ships=8, path="eight", seed=5))
    rt = ServiceRuntime(
        Monitor(CFG, aggregate=2, block_steps=BLOCK), ReportStore(tmp_path / "a.db")
    )
    rt.deployment = Deployment(rt, Role("aggregator", None, 2), KEY, BLOCK, "rank-1")
    calls: list[bool] = []
    rt.estimates_wanted = calls.append
    rt.start()
    try:
        for d in fleet.descriptors():
            rt.submit("descriptor", "", d.model_dump_json().encode())

        def send(steps: int, slices: int) -> None:
            for _ in range(steps):
                for whole in fleet.step().estimates:
                    for e in split_slices(whole, slices):
                        key = estimates_key("default", e.filter_id, e.slice_index, e.slice_count)
                        rt.submit("estimates", key, encode_estimates(e))

        def drained() -> bool:  # every message submitted so far handled by the worker
            c = rt.counters.snapshot()
            return bool(c["processed"] + c["dropped_total"] == c["received"])

        send(CFG.warmup + CFG.calibration_steps + 50, 1)
        _until(drained, "the reference period and 50 steps more")
        assert calls == [False], f"the stream left to the shards: {calls}"
        left = rt.left_to_shards
        send(5, 3)
        _until(drained, "5 steps in 3 slices")
        assert rt.left_to_shards == left + 5 * 4 * 3
        assert calls == [False, True] and rt.receives_estimates
        assert sum("slices" in p for p in rt.problems()) == 4, rt.problems()
        send(5, 2)
        _until(drained, "5 steps in 2 slices")
        assert rt.left_to_shards == left + 100
        assert calls == [False, True, False]
        assert not any("slices" in p for p in rt.problems())  # its shards are down: no tokens
    finally:
        rt.stop()


def test_the_hash_spreads_ships_and_is_stable():
    ids = np.arange(20_000, dtype=np.int64) * 10 + 235_000_000  # MMSI-like, last digit 0
    counts = np.bincount(shard_of(ids, 4), minlength=4)
    assert counts.min() > 0.23 * ids.size
    assert shard_of(np.array([235_000_000, 2**62 - 1]), 4).tolist() == [0, 2]  # fixed forever
    with pytest.raises(ValueError, match="K/N"):
        ShardSpec.parse("2 of 3")
    with pytest.raises(ValueError, match="0 .. N-1"):
        ShardSpec.parse("3/3")


def _block(shard: int, block: int, n: int = 2) -> Partial:
    sums = WindowSums(fused_n=5, t_start=float(block), t_end=block + 0.5, step_end=block * 10)
    sums.bank_tracks[0] = TrackCounts.of(np.array([0, 0, 1]))
    return Partial("default", shard, n, block, sums, "test")


def test_a_block_waits_for_every_shard_and_a_gone_shard_makes_it_incomplete():
    j = BlockJoiner(2, start_block=2, alive={0, 1})
    assert j.offer(_block(0, 1)) == [] and j.late == 1  # before the calibration's first block
    # shard 1 has not taken the calibration yet: its first block is 3; block 2 is dropped
    assert j.offer(_block(0, 2)) == [] and j.offer(_block(0, 3)) == []
    assert j.offer(_block(1, 3))[0].block == 3 and j.skipped == 1
    assert j.offer(_block(0, 3)) == [] and j.late == 2
    assert j.offer(_block(0, 4)) == []  # shard 1 alive, not there yet: wait
    (b4,) = j.offer(_block(1, 4))
    assert b4.block == 4 and not b4.missing and b4.sums.fused_n == 10
    # shard j's slot i is slot 2 i + j: a ship keeps its slot from block to block
    assert b4.sums.bank_tracks[0].counts.tolist() == [2, 2, 1, 1]
    assert j.offer(_block(0, 5)) == []
    (b5,) = j.set_alive({0})  # shard 1 died: block 5 will never be whole
    assert b5.missing == {1} and b5.sums.missing == {1} and j.incomplete == 1
    (b6,) = j.offer(_block(0, 6))  # nor will the next ones
    assert b6.missing == {1}
    j.set_alive({0, 1})  # shard 1 back, restarted: it gives block 8 first
    assert j.offer(_block(0, 7)) == []
    assert [x.block for x in j.offer(_block(1, 8))] == [7]  # it moved past 7: given up
    assert [x.block for x in j.offer(_block(0, 8))] == [8]


def test_partials_are_data_only():
    p = _block(1, 9)
    back = decode_partial(encode_partial(p))
    assert (back.shard, back.n_shards, back.block, back.source) == (1, 2, 9, "test")
    assert back.sums.bank_tracks[0].counts.tolist() == [2, 1]
    with pytest.raises(PartialError) as exc:
        decode_partial(b"FDIP\x05\x00\x00\x00{bad}")
    assert exc.value.reason == "bad_partial"
    bad = Partial("default", 3, 2, 0, WindowSums())
    with pytest.raises(PartialError, match="shard 3/2"):
        decode_partial(encode_partial(bad))
    nan = WindowSums(fused_sum=np.array([np.nan]))
    with pytest.raises(PartialError) as exc:
        decode_partial(encode_partial(Partial("default", 0, 1, 0, nan)))
    assert exc.value.reason == "non_finite" and "fused_sum" in str(exc.value)
    # the float arrays are checked as one run: the one with the inf is still named, behind
    # the track counts (integers) and other float arrays
    inf = _block(1, 9).sums
    inf.bank_sum = {0: np.zeros(3), 2: np.array([1.0, np.inf])}
    with pytest.raises(PartialError, match="NaN or inf in bank_sum/2") as exc:
        decode_partial(encode_partial(Partial("default", 1, 2, 9, inf)))
    assert exc.value.reason == "non_finite"
    with pytest.raises(PartialError, match="past the end"):
        decode_partial(encode_partial(p)[:-8])


def test_a_calibration_is_read_only_with_the_deployment_key():
    blob = sign(KEY, CalibrationMessage("default", 5, 10, {"alpha": 0.01}, b"state"))
    m = verify(KEY, blob)
    assert (m.first_block, m.block_steps, m.state) == (5, 10, b"state")
    with pytest.raises(SignatureError, match="bad signature"):
        verify(b"another key of sixteen bytes or more", blob)
    tampered = blob[:-1] + b"X"
    with pytest.raises(SignatureError, match="bad signature"):
        verify(KEY, tampered)
