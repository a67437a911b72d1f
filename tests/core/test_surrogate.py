import dataclasses

import numpy as np
import pytest
from numpy.testing import assert_allclose

from fdi_service.core.body_frame import body_regressors, rotate_to_body
from fdi_service.core.fusion import weights
from fdi_service.core.surrogate import (
    FusedSurrogate,
    clip_radius,
    clip_scores,
    cross_fitted_primary,
    fit_fused,
    fit_local,
    regressors,
)

CENTRES = np.array([[-500.0, -500.0], [500.0, -500.0], [-500.0, 500.0], [500.0, 500.0]])


def _fused_data(rng, n=40):
    phi = rng.normal(size=(n, 4, 3, 7))
    base = rng.normal(size=(n, 4, 3))
    pos = rng.uniform(-900, 900, (n, 2))
    w = weights(pos, CENTRES, 750.0)
    return phi, base, pos, w


def test_fused_gradient_against_finite_differences(rng):
    phi, base, pos, w = _fused_data(rng)
    theta = rng.normal(size=(3, 4, 7))
    sur = FusedSurrogate(theta, CENTRES, 750.0, np.ones(3 * 28 + 8))
    _, g = sur.gradient(phi, base, w, pos)

    def out(theta_flat):
        th = theta_flat[:84].reshape(3, 4, 7)
        c = theta_flat[84:].reshape(4, 2)
        s = FusedSurrogate(th, c, 750.0, np.ones(92))
        return s.evaluate(phi, base, weights(pos, c, 750.0))[1]

    x0 = np.concatenate([theta.ravel(), CENTRES.ravel()])
    for j in [0, 5, 30, 60, 83, 84, 87, 91]:
        h = 1e-6 if j < 84 else 1e-3
        xp, xm = x0.copy(), x0.copy()
        xp[j] += h
        xm[j] -= h
        assert_allclose(g[:, :, j], (out(xp) - out(xm)) / (2 * h), rtol=1e-5, atol=1e-9)


def test_fit_fused_recovers_exact_consequents(rng):
    phi, base, pos, w = _fused_data(rng, n=400)
    theta = rng.normal(size=(3, 4, 7))
    truth = FusedSurrogate(theta, CENTRES, 750.0, np.ones(92))
    target = truth.evaluate(phi, base, w)[1]
    fit = fit_fused(phi, base, w, pos, target, CENTRES, 750.0)
    assert_allclose(fit.theta, theta, atol=1e-8)
    assert fit.p == 92
    assert set(fit.rule_columns(2)) == set(np.arange(84).reshape(3, 4, 7)[:, 2, :].ravel()) | {
        84 + 4,
        84 + 5,
    }


def test_fit_local_and_primary_zero_mean_on_reference(rng):
    phi = rng.normal(size=(500, 3, 7))
    base = rng.normal(size=(500, 3))
    theta = rng.normal(size=(3, 7))
    target = base + np.einsum("nij,ij->ni", phi, theta) + 0.1 * rng.normal(size=(500, 3))
    sur = fit_local(phi, base, target)
    h = sur.primary(phi, base, target)
    assert_allclose(h.mean(axis=0), 0.0, atol=1e-10)  # normal equations
    assert_allclose(sur.gram(phi), np.einsum("ncp,ncq->pq", sur.gradient(phi), sur.gradient(phi)))


def test_cross_fitted_primary_leaves_each_fold_out(rng):
    n, k = 200, 5  # 7 consequents per channel, 160 rows per fit: a gap of ~8 %
    phi = rng.normal(size=(n, 3, 7))
    base = rng.normal(size=(n, 3))
    theta = rng.normal(size=(3, 7))
    # a misfit the linear model cannot represent (the own-output bank's case), plus noise
    target = base + np.einsum("nij,ij->ni", phi, theta) + 0.3 * phi[:, :, 0] ** 2
    target += 0.05 * rng.normal(size=(n, 3))
    fold = np.arange(n) * k // n
    sur = fit_local(phi, base, target)
    h = cross_fitted_primary(sur, phi, base, target, fold)
    # fold 2 by hand: least squares on the other rows, in the full fit's scaled coordinates
    out = fold == 2
    for c in range(3):
        th, *_ = np.linalg.lstsq(phi[~out, c], target[~out, c] - base[~out, c], rcond=None)
        e = base[out, c] + phi[out, c] @ th - target[out, c]
        assert_allclose(h[out, 7 * c : 7 * c + 7], e[:, None] * phi[out, c] / sur.scale[c])
    # out of fold the misfit is larger than in sample (the generalisation gap)
    h_in = sur.primary(phi, base, target)
    assert np.mean(h * h) > 1.05 * np.mean(h_in * h_in)
    # an exact model leaves nothing out of fold either
    exact = base + np.einsum("nij,ij->ni", phi, theta)
    assert_allclose(
        cross_fitted_primary(fit_local(phi, base, exact), phi, base, exact, fold), 0.0, atol=1e-9
    )


def test_increments_basis_is_translation_invariant(rng):
    hist = rng.normal(size=(10, 4, 3))
    u, e = rng.normal(size=(10, 3)), rng.normal(size=(10, 3))
    phi1, base1 = regressors(hist, u, e, "increments")
    phi2, base2 = regressors(hist + 1000.0, u, e, "increments")
    assert_allclose(phi1, phi2)
    assert_allclose(base2 - base1, 1000.0)


def test_body_regressors_invariant_to_rotating_the_sea(rng):
    """Turning the whole scene by an angle a (plane vectors by R(a), headings by +a)."""
    hy = np.cumsum(rng.normal(size=(6, 5, 3)), axis=1)
    he, hu = rng.normal(size=(6, 5, 3)), rng.normal(size=(6, 5, 3))
    z = hy[:, 4] + rng.normal(size=(6, 3))
    a = 0.7

    def turn(v, heading):
        out = rotate_to_body(np.full(v.shape[:-1], -a), v)  # R(-a)^T v = R(a) v
        if heading:
            out[..., 2] = v[..., 2] + a
        return out

    phi1, t1 = body_regressors(hy, he, hu, z)
    phi2, t2 = body_regressors(turn(hy, True), turn(he, False), turn(hu, False), turn(z, True))
    assert_allclose(phi1, phi2, atol=1e-9)
    assert_allclose(t1, t2, atol=1e-9)


def test_bounded_influence_keeps_the_bulk_and_shrinks_the_tail() -> None:
    """clip_scores: samples inside the radius are unchanged, those beyond it are shrunk onto
    it; a cross-fit keeps the full fit's radius; dropped columns stay out of H."""
    rng = np.random.default_rng(0)
    h = rng.normal(size=(2000, 4))
    h[:10] *= 50.0  # a few manoeuvring ships
    w, c = clip_radius(h, 0.99)
    out = clip_scores(h, w, c)
    d = np.sqrt(np.einsum("np,pq,nq->n", h, w, h))
    inside = d <= c
    np.testing.assert_array_equal(out[inside], h[inside])
    d_out = np.sqrt(np.einsum("np,pq,nq->n", out, w, out))
    np.testing.assert_allclose(d_out[~inside], c)
    assert inside.mean() == pytest.approx(0.99, abs=0.001)
    # in the bank model: zero columns dropped, the radius carried into the folds
    n = 600
    phi = np.concatenate([rng.normal(size=(n, 2, 3)), np.zeros((n, 2, 1))], axis=2)
    target = phi[:, :, 0] + 0.1 * rng.normal(size=(n, 2))
    sur = fit_local(phi, np.zeros((n, 2)), target)
    assert sur.keep is not None and sur.p == 6
    sur = dataclasses.replace(
        sur, clip=clip_radius(sur.primary(phi, np.zeros((n, 2)), target), 0.9)
    )
    fold = np.repeat(np.arange(5), n // 5)
    hc = cross_fitted_primary(sur, phi, np.zeros((n, 2)), target, fold)
    assert hc.shape == (n, 6)
    assert np.sqrt(np.einsum("np,pq,nq->n", hc, sur.clip[0], hc)).max() <= sur.clip[1] * (1 + 1e-9)
