"""The fused sums block by block (core.blocks) are the dense products, to rounding; on a
4 x 4 grid the monitor's windows are the same with them as without, and the min-max tests
from one factorisation are the per-set QR's."""

from __future__ import annotations

import numpy as np
import pytest

from fdi_service.core import blocks
from fdi_service.core.blocks import block_gram, block_outer, rule_table
from fdi_service.core.lsa import LocalTests
from fdi_service.monitor import Monitor, MonitorConfig
from vessel_sim.fleet import Fleet, FleetConfig


def test_block_sums_are_the_dense_products(rng):
    m, c, nl, k = 40, 3, 9, 5
    cols = [np.arange(l * k, (l + 1) * k) for l in range(nl)]
    p = nl * k
    w = np.zeros((m, nl))
    for i in range(m):  # 1 to 4 rules per ship, some ships none
        rules = rng.choice(nl, size=rng.integers(0, 5), replace=False)
        w[i, rules] = rng.uniform(0.1, 1.0, rules.size)
    g = rng.normal(size=(m, c, p))
    h = rng.normal(size=(m, p))
    live = np.zeros((m, p), bool)
    for l in range(nl):
        live[:, cols[l]] = (w[:, l] > 0)[:, None]
    g *= live[:, None, :]
    h *= live
    table = rule_table(cols, p)
    g2 = g.reshape(-1, p)
    assert np.allclose(block_gram(g, w, table), g2.T @ g2, rtol=1e-12, atol=1e-12)
    assert np.allclose(block_outer(h, w, table), h.T @ h, rtol=1e-12, atol=1e-12)


def test_one_factorisation_gives_every_minmax_test(rng):
    p = 120
    a = rng.normal(size=(p, p))
    v = a @ a.T / p + np.eye(p)
    t = LocalTests(v, rng.normal(size=(p, p)))
    x = 3 * rng.normal(size=p)
    sets = [np.arange(i, i + 23) for i in range(0, 115, 23)]
    old_way = [t.minmax_test(x, c, 0.01) for c in sets]
    for new, old in zip(t.minmax_tests(x, sets, 0.01), old_way, strict=True):
        assert new.statistic == pytest.approx(old.statistic, rel=1e-10)
        assert new.dof == old.dof
    deficient = LocalTests(v, np.hstack([a[:, :60], a[:, :60]]))  # rank 60 of 120: per set
    got = deficient.minmax_tests(x, sets[:2], 0.01)
    assert [r.statistic for r in got] == [
        deficient.minmax_test(x, c, 0.01).statistic for c in sets[:2]
    ]


def test_a_4x4_grid_gives_the_same_windows_block_by_block(monkeypatch):
    cfg = MonitorConfig(window=1200, calibration_steps=150, warmup=30)

    def run(block_from: int) -> list:
        monkeypatch.setattr(blocks, "BLOCK_SUMS_FROM", block_from)
        fleet = Fleet(FleetConfig(ships=40, rows=4, cols=4, seed=2))
        m = Monitor(cfg)
        for d in fleet.descriptors():
            m.add_descriptor(d)
        out = []
        for _ in range(300):
            for b in fleet.step().estimates:
                out += m.ingest(b)
        return out

    dense, by_blocks = run(10**9), run(1)
    assert len(dense) == len(by_blocks) >= 2
    for a, b in zip(dense, by_blocks, strict=True):
        assert a.global_ is not None and b.global_ is not None
        assert b.global_.statistic == pytest.approx(a.global_.statistic, rel=1e-7)
        assert [r.statistic for r in b.minmax] == pytest.approx(
            [r.statistic for r in a.minmax], rel=1e-6
        )
