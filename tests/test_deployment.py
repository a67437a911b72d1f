"""A sharded deployment as real processes on two simulated hosts (on loopback): an
``fdi-router`` each, the second connected to the first, and every process a Zenoh client of
its host's router, so that they meet only through the routers. Two shards, an active
aggregator and a hot standby; the seeded fleet with d11 +1 % in filter 2, its batches cut in
2 slices of ships, one per shard (:func:`benchmarks.deployment.drill`, the layout the
sharding benchmark measures; the benchmark's run sends whole batches).
The active aggregator is killed (-9) mid-run: the standby takes over, no alarm is lost or put
twice, and its reports are the ones the active one wrote; then a shard is killed: the windows
without its ships are reported incomplete, never healthy."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks.deployment import drill

pytestmark = [pytest.mark.e2e, pytest.mark.slow]
ONSET = 2100.0  # the d11 fault's start [s]


def test_two_shards_an_aggregator_and_a_standby_through_a_router(tmp_path: Path) -> None:
    run = drill(tmp_path, steps=3900, onset=ONSET, speed=40.0, slices=2, say=lambda _: None)
    reports, theirs = run.standby, run.active
    # the simulator cut its batches in 2 slices: each shard received its own slice only (the
    # hash puts 7 of the ships 0-7 in slice 0), the two together the stream once; whole
    # batches would have brought each shard the whole stream. The standby received the
    # stream only until its fleet was calibrated, then left it to the shards.
    got = run.received_bytes
    assert 0 < got["shard1"] < 0.3 * got["stream"], got
    assert got["shard0"] + got["shard1"] < 1.05 * got["stream"], got
    assert 0 < got["standby"] < 0.8 * got["stream"] and not run.standby_receives, got
    # the standby took over before a window closed without an active aggregator's alarms
    assert run.windows_at_takeover - run.windows_at_kill <= 1, run
    # the standby wrote every window the active one did, the same
    assert theirs and [r.window_index for r in theirs] == [
        r.window_index for r in reports[: len(theirs)]
    ]
    for a, b in zip(theirs, reports, strict=False):
        assert a.model_dump() == b.model_dump()
    after = run.after_onset
    assert after and all(r.isolated[:1] == [2] for r in after), [r.summary for r in reports]
    assert not any(r.alarm for r in run.tested if r.window_end < ONSET)
    # the windows after the shard's death are incomplete: not tested, no filter healthy
    gone = run.incomplete
    assert gone and all(r.window_index > run.shard_gone_after - 2 for r in gone)
    for r in gone:
        assert r.incomplete_shards == [1] and not r.alarm
        assert set(r.status.values()) == {"unmonitored"}
    # every alarm of every window reached the listener once: none lost, none twice
    ids = run.ids
    assert len(ids) == len(set(ids)), ids
    assert run.expected == {
        f"default:{r.window_index}:{l}" for r in reports if r.alarm for l in r.isolated
    }
    assert run.expected and run.expected <= set(ids), (sorted(run.expected - set(ids)), ids)
    # the clients' Listener passes each alarm on once, whatever the standby repeated
    assert sorted(a.alarm_id for a in run.passed) == sorted(set(ids))
    assert run.repeated == len(ids) - len(set(ids))
