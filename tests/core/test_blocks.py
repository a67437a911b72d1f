"""The fused gradient and sums in each ship's own rules (core.blocks) are the dense ones, to
rounding, on a grid where every ship has a few of the rules and some consequents are not
tested; and the min-max tests from one factorisation are the per-set QR's."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.testing import assert_allclose

from fdi_service.core.blocks import active_rules, compact_gram, compact_sum, scatter
from fdi_service.core.fusion import weights
from fdi_service.core.lsa import LocalTests
from fdi_service.core.surrogate import FusedSurrogate

SPREAD = 600.0
GRID = np.arange(5) * 1000.0
CENTRES = np.array([[x, y] for y in GRID for x in GRID])  # 5 x 5 rules, 1 km apart


def _mask(pos: np.ndarray) -> np.ndarray:
    """A ship is tracked by the cells within 800 m of it (1 to 4 of the 25), none for the
    ships outside the grid."""
    d = np.abs(pos[:, None, :] - CENTRES[None, :, :]).max(axis=2)
    return d < 800.0


def _data(rng, n=120):
    pos = rng.uniform(-300, 4300, (n, 2))
    pos[:5] = [-2000.0, -2000.0]  # no filter tracks these
    mask = _mask(pos)
    w = weights(pos, CENTRES, SPREAD, mask)
    phi = rng.normal(size=(n, 25, 3, 7)) * mask[:, :, None, None]
    base = rng.normal(size=(n, 25, 3)) * mask[:, :, None]
    return phi, base, pos, w, mask


def _model(rng, keep=None):
    theta = rng.normal(size=(3, 25, 7))
    scale = rng.uniform(0.5, 2.0, 3 * 25 * 7 + 50)
    return FusedSurrogate(theta, CENTRES, SPREAD, scale, keep)


def test_a_ships_rules_are_its_weighed_ones_padded(rng):
    _, _, _, w, mask = _data(rng)
    rules = active_rules(w)
    assert rules.shape == (w.shape[0], mask.sum(axis=1).max())
    for i in range(w.shape[0]):
        own = np.flatnonzero(w[i] > 0)
        assert rules[i, : own.size].tolist() == own.tolist()
        assert (rules[i, own.size :] == 25).all()
    assert (rules[:5] == 25).all()


def test_the_compact_gradient_is_the_derivative_of_the_ts_output(rng):
    phi, base, pos, w, mask = _data(rng)
    sur = FusedSurrogate(rng.normal(size=(3, 25, 7)), CENTRES, SPREAD, np.ones(3 * 175 + 50))
    yts, g = sur.gradient(phi, base, w, pos)  # dense rows of the compact gradient
    assert_allclose(yts, sur.evaluate(phi, base, w)[1], atol=1e-12)

    def out(x):
        th, c = x[:525].reshape(3, 25, 7), x[525:].reshape(25, 2)
        s = FusedSurrogate(th, c, SPREAD, np.ones(575))
        return s.evaluate(phi, base, weights(pos, c, SPREAD, mask))[1]

    x0 = np.concatenate([sur.theta.ravel(), CENTRES.ravel()])
    # consequents of rules 0, 6, 12 and 24 on each channel, centre coordinates of 0, 7, 12
    for j in [0, 45, 90, 170, 175 + 44, 350 + 90, 525, 525 + 15, 525 + 24]:
        h = 1e-6 if j < 525 else 1e-3
        xp, xm = x0.copy(), x0.copy()
        xp[j] += h
        xm[j] -= h
        assert_allclose(g[:, :, j], (out(xp) - out(xm)) / (2 * h), rtol=1e-5, atol=1e-8)


@pytest.mark.parametrize(
    ("dropped", "every_rule"), [(False, False), (True, False), (False, True), (True, True)]
)
def test_the_compact_sums_are_the_dense_products(rng, dropped, every_rule):
    phi, base, pos, w, _ = _data(rng)
    if every_rule:  # every filter tracks every ship: one set of rules, the dense product
        w = weights(pos, CENTRES, SPREAD)
    keep = None
    if dropped:  # some consequents not tested, and rule 3 untested altogether
        keep = rng.uniform(size=(3, 25, 7)) > 0.2
        keep[:, 3, :] = False
    sur = _model(rng, keep)
    lay = sur.layout()
    assert lay.p == sur.p
    yts, g, rules = sur.compact_gradient(phi, base, w, pos, lay)
    assert rules.shape[1] == 25 if every_rule else rules.shape[1] < 25 // 2
    dense = scatter(g, rules, lay)
    yd, gd = sur.gradient(phi, base, w, pos)
    assert_allclose(dense, gd)
    # the unscaled model's gradient (checked against finite differences above), in the
    # tested columns, over their scale
    unit = FusedSurrogate(sur.theta, CENTRES, SPREAD, np.ones(sur.scale.size))
    cols = np.arange(sur.scale.size) if sur.kept is None else sur.kept
    assert_allclose(gd, unit.gradient(phi, base, w, pos)[1][:, :, cols] / sur.scale[cols])
    g2 = dense.reshape(-1, lay.p)
    hr = np.einsum("nc,ncrk->nrk", yts - 0.3, g)
    h = scatter(hr, rules, lay)
    assert_allclose(h, np.einsum("nc,ncp->np", yd - 0.3, gd), atol=1e-12)
    assert_allclose(compact_sum(hr, rules, lay), h.sum(axis=0), atol=1e-11)
    prior = rng.normal(size=(lay.p, lay.p))
    got = compact_gram(g, rules, lay, prior.copy())
    assert_allclose(got, prior + g2.T @ g2, rtol=1e-12, atol=1e-11)
    outer = compact_gram(hr[:, None], rules, lay, np.zeros((lay.p, lay.p)))
    assert_allclose(outer, h.T @ h, rtol=1e-12, atol=1e-11)
    h_cal, gram_cal = sur.primary_and_gram(phi, base, w, pos, np.full((phi.shape[0], 3), 0.3))
    assert_allclose(h_cal, h, atol=1e-12)
    assert_allclose(gram_cal, g2.T @ g2, rtol=1e-12, atol=1e-11)
    with pytest.raises(ValueError, match="C-contiguous"):
        compact_gram(g, rules, lay, np.zeros((lay.p, lay.p)).T[:, :])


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
