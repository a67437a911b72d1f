"""Consistency tests on synthetic innovations with known covariances (seeded Monte Carlo)."""

import numpy as np
from numpy.testing import assert_allclose

from fdi_service.core.consistency import (
    WHITENESS_LAGS,
    ConsistencySums,
    consistency_tests,
    whiten,
)


def _window(rng, n, *, bias=0.0, rho=0.0):
    a = rng.normal(size=(n, 3, 3))
    cov = a @ np.swapaxes(a, 1, 2) + np.eye(3)
    w = rng.standard_normal((n + 20, 3))
    for k in range(1, n + 20):
        w[k] = rho * w[k - 1] + np.sqrt(1 - rho**2) * w[k]
    w = w[20:] + bias
    e = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), w)
    return e, cov


def _sums(e, cov):
    s = ConsistencySums()
    w = whiten(e, cov)
    lags = np.array(WHITENESS_LAGS)
    idx = np.arange(len(e))[:, None] - lags
    s.add(e, w, w[np.maximum(idx, 0)], idx >= 0)
    return s


def test_whiten_inverts_the_covariance(rng):
    e, cov = _window(rng, 50)
    w = whiten(e, cov)
    assert_allclose(
        np.einsum("ni,ni->n", w, w),
        np.einsum("ni,ni->n", e, np.linalg.solve(cov, e[..., None])[..., 0]),
    )


def test_calibrated_under_h0_and_sensitive_to_faults(rng):
    reps, alpha = 300, 0.05
    fails = {"nis": 0, "whiteness": 0, "nme": 0, "mse": 0}
    ref = _sums(*_window(rng, 5000))
    for _ in range(reps):
        r = consistency_tests(_sums(*_window(rng, 500)), alpha, ref.mse)
        for f in r.failed:
            fails[f] += 1
    tol = 4 * np.sqrt(alpha * (1 - alpha) / reps)
    for name in ("nis", "whiteness", "nme"):
        assert abs(fails[name] / reps - alpha) < tol, (name, fails)
    assert consistency_tests(_sums(*_window(rng, 500, bias=0.3)), alpha, ref.mse).failed
    assert (
        "whiteness" in consistency_tests(_sums(*_window(rng, 500, rho=0.3)), alpha, ref.mse).failed
    )


def test_sums_merge(rng):
    e, cov = _window(rng, 100)
    a, b = _sums(e[:60], cov[:60]), _sums(e[60:], cov[60:])
    m = a + b
    assert m.n == 100 and m.nis == a.nis + b.nis
