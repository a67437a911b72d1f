import numpy as np
from numpy.testing import assert_allclose

from fdi_service.core.fusion import output_centre_gradient, weights, wrap_angle

CENTRES = np.array([[-500.0, -500.0], [500.0, -500.0], [-500.0, 500.0], [500.0, 500.0]])


def test_weights_normalised_and_masked(rng):
    pos = rng.uniform(-1500, 1500, (50, 2))
    mask = rng.random((50, 4)) > 0.3
    w = weights(pos, CENTRES, 750.0, mask)
    has = mask.any(axis=1)
    assert_allclose(w[has].sum(axis=1), 1.0)
    assert np.all(w[~mask] == 0)
    assert np.all(w[~has] == 0)


def test_weights_far_away_do_not_underflow():
    w = weights(np.array([[1e6, -1e6]]), CENTRES, 750.0)
    assert np.isfinite(w).all()
    assert_allclose(w.sum(), 1.0)


def test_centre_gradient_against_finite_differences(rng):
    pos = rng.uniform(-1000, 1000, (7, 2))
    ybar = rng.normal(size=(7, 4))
    v = 750.0

    def yts(c):
        return np.sum(weights(pos, c, v) * ybar, axis=1)

    w = weights(pos, CENTRES, v)
    g = output_centre_gradient(pos, CENTRES, v, w) * (ybar - yts(CENTRES)[:, None])[:, :, None]
    h = 1e-3
    for l in range(4):
        for d in range(2):
            cp, cm = CENTRES.copy(), CENTRES.copy()
            cp[l, d] += h
            cm[l, d] -= h
            fd = (yts(cp) - yts(cm)) / (2 * h)
            assert_allclose(g[:, l, d], fd, rtol=1e-6, atol=1e-12)


def test_wrap_angle():
    a = np.array([0.0, np.pi, -np.pi, 3 * np.pi, 7.0, -7.0])
    w = wrap_angle(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
