"""A step's per-filter work done as one stack (track rings, consistency sums, bank sums)
equals the same work done filter by filter."""

import copy
import dataclasses

import numpy as np
import pytest

from fdi_service.core.consistency import ConsistencySums
from fdi_service.core.surrogate import HISTORY
from fdi_service.monitor import FleetMonitor, MonitorConfig
from fdi_service.monitor.rows import step_rows
from fdi_service.monitor.sums import WindowSums
from fdi_service.monitor.tracks import WLAG, ShipSlots, TrackRings
from vessel_sim.fleet import Fleet, FleetConfig

RING_FIELDS = ("hy", "he", "hu", "hw", "hm", "logdet", "last_step", "run")


def _batch(rng, n):
    a = rng.normal(size=(n, 3, 3))
    cov = a @ a.transpose(0, 2, 1) + 3 * np.eye(3)
    return rng.normal(size=(n, 3)), rng.normal(size=(n, 3)), cov, rng.normal(size=(n, 3))


def test_rings_pushed_as_a_block_equal_rings_pushed_row_by_row():
    rng = np.random.default_rng(1)
    block = TrackRings(4)
    slots = ShipSlots(block)
    slots.slots(np.arange(10, 20))
    single = copy.deepcopy(block)
    for k in range(12):
        # rows 0-1 on the same run of slots, row 2 on scattered ones, row 3 on a shorter
        # run; a row skips a step now and then (its tracks restart)
        idx = [np.arange(10), np.arange(10), np.array([1, 4, 7, 8]), np.arange(2, 9)]
        rows = [l for l in range(4) if (k + l) % 5 != 0]
        items = []
        for l in rows:
            y, e, s, u = _batch(rng, idx[l].size)
            measured = None if l % 2 else rng.random(idx[l].size) > 0.3
            items.append((l, idx[l], y, e, s, u, measured))
        rng.shuffle(items)
        z_block = block.push_rows(items, k)
        for it, z in zip(items, z_block, strict=True):
            z_one = single.push(it[0], it[1], k, *it[2:6], measured=it[6])
            np.testing.assert_array_equal(z, z_one)
    for name in RING_FIELDS:
        np.testing.assert_allclose(getattr(block, name), getattr(single, name), rtol=1e-15)


@pytest.fixture(scope="module")
def monitoring():
    """A monitor of 6 ships past its calibration, and the rows of its last step."""
    cfg = MonitorConfig(window=1200, calibration_steps=800, warmup=300)
    fleet = Fleet(FleetConfig(ships=6, path="eight", seed=5))
    fm = FleetMonitor("default", cfg, fleet.descriptors())
    while fm.phase != "monitoring":
        for e in fleet.step().estimates:
            fm.ingest(e)
    for _ in range(3):
        for e in fleet.step().estimates:
            fm.ingest(e)
    r = step_rows(
        fm.last_processed,
        0.0,
        fm.rings,
        fm.last_valid,
        fm.last_z,
        bank_channels=fm.bank.channels,
        own_output=cfg.bank_target == "output",
        phys={},
    )
    assert r.valid.all()
    return fm, r


def _masked(r, sparse=False):
    """``r`` with some samples that do not count (``sparse``: most of them, as on a large
    grid, where the families go filter by filter)."""
    valid = r.valid.copy()
    if sparse:
        valid[:, 2:] = False
        valid[0, 4] = True
    else:
        valid[1, 0] = valid[2, -1] = valid[3, 1:3] = False
    out = dataclasses.replace(r, valid=valid)
    assert out.dense is not sparse
    return out


def _sums_equal(a: WindowSums, b: WindowSums) -> None:
    assert a.bank_n == b.bank_n
    for name in ("bank_sum", "bank_gram"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.keys() == y.keys()
        for l in x:
            np.testing.assert_allclose(x[l], y[l], rtol=1e-12, atol=1e-12 * np.abs(y[l]).max())


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("mixed", [False, True])
def test_bank_sums_of_the_stack_equal_the_filters_one_by_one(monitoring, mixed, masked):
    fm, r = monitoring
    r = _masked(r) if masked else r
    bank = copy.deepcopy(fm.bank)
    if mixed:  # one filter with a dropped regressor: it cannot join the stack
        sur = bank.models[1]
        keep = np.ones(sur.theta.shape, bool)
        keep[0, 5] = False
        bank.models[1] = dataclasses.replace(sur, keep=keep)
    stacked = bank._stackable(r)
    assert stacked == ([0, 2, 3] if mixed else [0, 1, 2, 3])
    assert bank._stackable(_masked(r, sparse=True)) == []  # filter by filter
    a, b = WindowSums(), WindowSums()
    bank.accumulate(r, a)
    for l, (ph, ba, tg, tr) in r.bank.items():
        bank.add_rows(l, ph, ba, tg, b, tr)
    _sums_equal(a, b)
    if mixed:
        assert a.bank_sum[1].size == b.bank_sum[1].size == bank.models[1].p


@pytest.mark.parametrize("sparse", [False, True])
def test_consistency_sums_of_the_stack_equal_the_filters_one_by_one(monitoring, sparse):
    fm, r = monitoring
    r = _masked(r, sparse)
    stacked: dict[int, ConsistencySums] = {}
    fm.consistency.accumulate(r, fm.rings, stacked)
    lags = np.array([1, 2, 5, 10])
    for l in range(r.valid.shape[0]):
        sel = np.nonzero(r.valid[l])[0]
        hw = fm.rings.hw[l, r.ships[sel]]
        lagged = hw[:, WLAG - lags]
        ok = (fm.rings.run[l, r.ships[sel], None] > lags) & np.any(lagged != 0.0, axis=-1)
        one = ConsistencySums()
        one.add(r.he[l, sel, HISTORY], hw[:, WLAG], lagged, ok)
        s = stacked[l]
        assert (s.n, s.m) == (one.n, one.m) and s.n == sel.size
        for name in ("nis", "w_sum", "sq", "sq2", "lag_n", "lag_sum"):
            np.testing.assert_allclose(getattr(s, name), getattr(one, name), rtol=1e-12)
