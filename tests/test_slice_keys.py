"""Ship-slice keys over real Zenoh sessions on loopback: a publisher that cuts its batches in 2
slices (``fleet-sim run --slices 2``, ``Reporter(slices=2)``) puts slice s of 2 on
``.../estimates/2/s``; the subscriptions of shard K of 2 (:func:`estimate_subscriptions`)
bring it slice K only, those of one process or an aggregator every slice, and the slices of a
step merge into the batch the publisher cut."""

from __future__ import annotations

import threading
import time
from collections import defaultdict
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from clients.reporter import Reporter
from fdi_service.bus import estimate_subscriptions
from fdi_service.cluster.shards import ShardSpec
from fdi_service.schema import decode_estimates, merge_slices, ship_slice
from fdi_service.zenoh_config import zenoh_config
from vessel_sim.bus import SimulatorBus
from vessel_sim.fleet import Fleet, FleetConfig

from .conftest import free_port
from .test_reporter import _batch

pytestmark = pytest.mark.e2e
STEPS = 12
SHIPS = 40


class _Got:
    """What one reader's subscriptions brought: (key, payload) pairs, thread-safe."""

    def __init__(self) -> None:
        self.items: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()

    def __call__(self, sample: Any) -> None:
        with self.lock:
            self.items.append((str(sample.key_expr), sample.payload.to_bytes()))

    def __len__(self) -> int:
        with self.lock:
            return len(self.items)


def _wait(readers: dict[str, _Got], counts: dict[str, int], timeout: float = 60.0) -> None:
    """Until every reader has its count of messages (bounded: reliable transport, no drops
    expected; a shortfall fails with the counts)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if all(len(readers[k]) >= n for k, n in counts.items()):
            return
        time.sleep(0.05)
    raise AssertionError({k: len(v) for k, v in readers.items()})


def test_a_shard_receives_its_slice_only_and_the_slices_merge_into_the_batch() -> None:
    import zenoh

    ep = f"tcp/127.0.0.1:{free_port()}"
    readers = {"all": _Got(), "shard0": _Got(), "shard1": _Got()}
    specs = {"all": None, "shard0": ShardSpec(0, 2), "shard1": ShardSpec(1, 2)}
    cfg = FleetConfig(ships=SHIPS, path="eight", seed=3)
    with zenoh.open(zenoh_config(listen=[ep])) as s:
        subs = [
            s.declare_subscriber(key, readers[name])
            for name, spec in specs.items()
            for key in estimate_subscriptions("default", spec)
        ]
        bus = SimulatorBus(zenoh_config(connect=[ep]), Fleet(cfg), publish_truth=False, slices=2)
        with bus:
            assert bus.wait_for_subscribers(30)
            bus.run(STEPS, speed=0)
            n = Fleet(cfg).n_filters
            _wait(readers, {"all": 2 * n * STEPS, "shard0": n * STEPS, "shard1": n * STEPS})
        for sub in subs:
            sub.undeclare()
    # each shard got its own slice of every batch, on its slice's key, and nothing else
    for k in (0, 1):
        got = readers[f"shard{k}"].items
        assert len(got) == n * STEPS
        for key, payload in got:
            b = decode_estimates(payload)
            assert key.endswith(f"/estimates/2/{k}") and (b.slice_index, b.slice_count) == (k, 2)
            assert (ship_slice(b.ship_ids, 2) == k).all()
    # every slice reached the single reader; a step's two merge into the publisher's batch
    parts: dict[tuple[int, int], list[Any]] = defaultdict(list)
    for _, payload in readers["all"].items:
        b = decode_estimates(payload)
        parts[b.filter_id, b.step].append(b)
    ref = Fleet(cfg)
    for step in range(STEPS):
        for whole in ref.step().estimates:
            merged = merge_slices(parts[whole.filter_id, whole.step])
            assert_array_equal(merged.ship_ids, whole.ship_ids)
            assert_array_equal(merged.innovation, whole.innovation)
            np.testing.assert_allclose(merged.innovation_cov, whole.innovation_cov, atol=1e-15)
            assert len(parts[whole.filter_id, whole.step]) == 2, step


def test_the_reporter_cuts_its_batches_in_slices_too() -> None:
    import zenoh

    ep = f"tcp/127.0.0.1:{free_port()}"
    d = Fleet(FleetConfig()).descriptors()[1]
    got = {"all": _Got(), "shard1": _Got()}
    n = 30
    arrays = {**_batch(n), "ship_ids": np.arange(n) * 11}
    with zenoh.open(zenoh_config(listen=[ep])) as s:
        subs = [
            s.declare_subscriber(k, got["all"]) for k in estimate_subscriptions("default", None)
        ]
        subs += [
            s.declare_subscriber(k, got["shard1"])
            for k in estimate_subscriptions("default", ShardSpec(1, 2))
        ]
        with (
            zenoh.open(zenoh_config(connect=[ep])) as pub,
            Reporter(pub, d, pace_interval=0, slices=2) as rep,
        ):
            deadline = time.monotonic() + 30
            while not all(p.matching_status.matching for p in rep._pubs):
                assert time.monotonic() < deadline, "no subscriber matched the slices' keys"
                time.sleep(0.05)
            for k in range(3):
                rep.publish(k, float(k), **arrays)
            _wait(got, {"all": 6, "shard1": 3})
        for sub in subs:
            sub.undeclare()
    mine = ship_slice(arrays["ship_ids"], 2) == 1
    for key, payload in got["shard1"].items:
        b = decode_estimates(payload)
        assert key == "fleet/default/filters/1/estimates/2/1"
        assert_array_equal(b.ship_ids, arrays["ship_ids"][mine])
    with pytest.raises(ValueError):
        Reporter(None, d, slices=0)
