"""Consistency tests on synthetic innovations with known covariances (seeded Monte Carlo)."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from fdi_service.core.consistency import (
    WHITENESS_LAGS,
    ConsistencySums,
    consistency_tests,
    whiten,
    whiten_logdet,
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


@pytest.mark.parametrize("m", [1, 2, 3, 4])
@pytest.mark.parametrize("shape", [(50,), (3, 7), (0,)])
def test_whitening_is_the_cholesky_factor_s(rng, m, shape):
    """The written-out 3 x 3 factor (and the np.linalg path of other sizes) is L^-1 e and
    log det S of np.linalg, over any stack, with scales as unlike as metres and radians."""
    a = rng.normal(size=(*shape, m, m))
    cov = a @ np.swapaxes(a, -1, -2) + 0.1 * np.eye(m)
    cov[..., 0, :] *= 100.0
    cov[..., :, 0] *= 100.0
    cov[..., -1, :] *= 1e-3
    cov[..., :, -1] *= 1e-3
    e = rng.normal(size=(*shape, m))
    w, logdet = whiten_logdet(e, cov)
    chol = np.linalg.cholesky(cov)
    assert_allclose(w, np.linalg.solve(chol, e[..., None])[..., 0], rtol=1e-10, atol=1e-12)
    assert_allclose(logdet, np.linalg.slogdet(cov)[1], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("zero", [0, 1, 2])
def test_whitening_refuses_a_covariance_that_is_not_positive_definite(zero):
    cov = np.repeat(np.eye(3)[None], 4, axis=0)
    cov[2, zero, zero] = 0.0
    with pytest.raises(np.linalg.LinAlgError):
        whiten_logdet(np.zeros((4, 3)), cov)
    cov[2, zero, zero] = np.nan
    with pytest.raises(np.linalg.LinAlgError):
        whiten_logdet(np.zeros((4, 3)), cov)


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
    for _ in range(reps):
        ref = _sums(*_window(rng, 5000))  # a new reference each time: its noise is in the sd
        r = consistency_tests(_sums(*_window(rng, 500)), alpha, ref)
        for f in r.failed:
            fails[f] += 1
    tol = 4 * np.sqrt(alpha * (1 - alpha) / reps)
    for name in fails:
        assert abs(fails[name] / reps - alpha) < tol, (name, fails)
    assert consistency_tests(_sums(*_window(rng, 500, bias=0.3)), alpha, ref).failed
    assert "whiteness" in consistency_tests(_sums(*_window(rng, 500, rho=0.3)), alpha, ref).failed


def _scaled(rng, n, scale):
    """Innovations with channel sd ``scale`` (m and rad: the heading's is tiny), white."""
    e = rng.standard_normal((n, 3)) * scale
    cov = np.broadcast_to(np.diag(np.square(scale)), (n, 3, 3)).copy()
    return e, cov


def test_mse_threshold_follows_the_reference_kurtosis(rng):
    """With a negligible heading channel |e|^2 is chi2(2): kappa = 1, and the MSE test keeps
    its level; the chapter-style sd sqrt(2 / (3 N)) would fire ~3x too often at 1 %."""
    scale = np.array([1.0, 1.0, 3e-3])
    assert abs(_sums(*_scaled(rng, 20_000, scale)).kappa - 1.0) < 0.05
    assert abs(_sums(*_scaled(rng, 20_000, np.ones(3))).kappa - 2 / 3) < 0.04
    reps, alpha, n, n_ref = 2000, 0.01, 500, 5000
    fired = old_rule = 0
    for _ in range(reps):
        ref = _sums(*_scaled(rng, n_ref, scale))
        r = consistency_tests(_sums(*_scaled(rng, n, scale)), alpha, ref)
        fired += "mse" in r.failed
        old_rule += r.mse_ratio > 1 + 2.326 * np.sqrt(2 / (3 * n))
        assert (r.mse_pvalue < alpha) == ("mse" in r.failed)
    tol = 4 * np.sqrt(alpha * (1 - alpha) / reps)
    assert abs(fired / reps - alpha) < tol, fired
    assert old_rule / reps > alpha + tol, old_rule
    r = consistency_tests(_sums(*_scaled(rng, n, scale * 1.1)), alpha, ref)
    assert "mse" in r.failed and r.mse_pvalue < 1e-4


def test_mse_without_reference_is_nan(rng):
    r = consistency_tests(_sums(*_scaled(rng, 100, np.ones(3))), 0.01, None)
    assert np.isnan(r.mse_reference) and np.isnan(r.mse_pvalue) and "mse" not in r.failed


def test_sums_merge(rng):
    e, cov = _window(rng, 100)
    a, b = _sums(e[:60], cov[:60]), _sums(e[60:], cov[60:])
    m = a + b
    assert m.n == 100 and m.nis == a.nis + b.nis
    assert np.isclose(m.sq2, a.sq2 + b.sq2) and np.isclose(m.kappa, _sums(e, cov).kappa)
