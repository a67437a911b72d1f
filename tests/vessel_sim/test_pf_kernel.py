"""The compiled particle-filter cycle against its numpy reference and textbook formulas."""

import numpy as np
from numpy.testing import assert_allclose, assert_array_equal

from fdi_service.models.ship import SUPPLY_VESSEL, rk4_step, wrap_angle
from vessel_sim.filters.grid_pf import resample
from vessel_sim.filters.joint import ParticleFilter
from vessel_sim.models.augmented import CoastalRadar
from vessel_sim.positioning import PositioningConfig


def _pf(n=1000, seed=3, engine="compiled"):
    cfg = PositioningConfig()
    q = cfg.process_noise()
    idx = np.r_[0:3, 6:9]
    x0 = np.zeros(6)
    x0[3] = 1.0
    return ParticleFilter(
        cfg.vessel, q[np.ix_(idx, idx)], cfg.measurement_noise(), cfg.ts, cfg.radar, x0,
        np.diag([4.0, 4.0, 0.04, 0.1, 0.1, 1e-4]), n, seed=seed, engine=engine,
    )  # fmt: skip


def test_weights_match_the_likelihood_of_the_joint_measurement():
    pf = _pf()
    rng = np.random.default_rng(1)
    pf.particles[:, 2] = rng.uniform(-np.pi, np.pi, pf.n)  # headings across the wrap
    logw0 = np.log(rng.dirichlet(np.ones(pf.n)))
    pf.logw = logw0.copy()
    pf.threshold = 0.0  # no resampling: compare the weights themselves
    z = pf.radar.measure(np.r_[1.0, -2.0, 3.1, 0, 0, 0]) + rng.normal(0, 0.5, 4)
    pf.update(z)
    e = z - pf.radar.measure(pf.particles)
    e[:, 2] = wrap_angle(e[:, 2])
    ref = logw0 - 0.5 * np.einsum("ni,ij,nj->n", e, pf.r_inv, e)
    ref -= np.logaddexp.reduce(ref)
    assert_allclose(pf.logw, ref, rtol=0, atol=1e-9)
    assert_allclose(np.exp(pf.logw).sum(), 1.0, rtol=1e-12)
    assert_allclose(pf.effective_size(), 1.0 / np.sum(np.exp(ref) ** 2), rtol=1e-9)


def test_resampling_matches_the_numpy_searchsorted_form_with_the_same_draws():
    rng = np.random.default_rng(7)
    m, n, dim = 5, 400, 6
    x = rng.normal(0, 1, (m, n, dim)) * [10, 10, 0.1, 1, 1, 0.01]
    logw = rng.normal(0, 2, (m, n))
    logw -= np.logaddexp.reduce(logw, axis=1, keepdims=True)
    logw[2] = -np.inf
    logw[2, 17] = 0.0  # all weight on one particle: every copy is that one
    for roughening in (0.0, 1.0):
        a = resample(logw, x, np.random.default_rng(11), roughening)
        b = resample(logw, x, np.random.default_rng(11), roughening, "numpy")
        assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    plain = resample(logw, x, rng, 0.0)
    assert_array_equal(plain[2], np.broadcast_to(x[2, 17], (n, dim)))


def test_time_update_is_the_ship_rk4_step_plus_the_factored_noise():
    pf = _pf(n=300)
    u = np.array([8e4, -2e4, 1e6])
    before = pf.particles.copy()
    state = pf.rng.bit_generator.state
    pf.predict(u)
    rng = np.random.default_rng()
    rng.bit_generator.state = state
    noise = rng.standard_normal(before.shape) @ pf.q_chol.T
    m_inv, d = SUPPLY_VESSEL.model_matrices()
    ref = rk4_step(before, u, m_inv, d, pf.ts)[0] + noise
    assert_allclose(pf.particles, ref, rtol=1e-10, atol=1e-10)


def test_a_seeded_filter_tracks_a_straight_run():
    """The compiled cycle end to end: the position error of the estimate stays at the noise."""
    pf = _pf(n=1000, seed=5)
    radar: CoastalRadar = pf.radar
    sd = np.sqrt(np.diag(PositioningConfig().measurement_noise()))
    m_inv, d = SUPPLY_VESSEL.model_matrices()
    u = np.array([SUPPLY_VESSEL.d11, 0.0, 0.0])  # holds 1 m/s on heading 0
    rng = np.random.default_rng(2)
    x = np.r_[0.0, 0.0, 0.0, 1.0, 0.0, 0.0]
    errors = []
    for k in range(200):
        pf.update(radar.measure(x) + rng.normal(0, 1, 4) * sd)
        if k > 50:
            errors.append(np.hypot(*(pf.estimate()[:2] - x[:2])))
        pf.predict(u)
        x = rk4_step(x, u, m_inv, d, pf.ts)[0]
    assert pf.resamples > 0
    assert np.sqrt(np.mean(np.square(errors))) < 2 * sd[0]


def test_engines_agree_over_a_seeded_run_with_resampling():
    fast, ref = _pf(n=500, seed=9), _pf(n=500, seed=9, engine="numpy")
    radar = fast.radar
    rng = np.random.default_rng(4)
    x = np.r_[0.0, 0.0, 0.3, 1.0, 0.2, 0.001]
    u = np.array([5e4, 1e4, 2e5])
    m_inv, d = SUPPLY_VESSEL.model_matrices()
    for _ in range(40):
        z = radar.measure(x) + rng.normal(0, 0.5, 4)
        fast.update(z)
        ref.update(z)
        assert_allclose(fast.logw, ref.logw, rtol=0, atol=1e-8)
        fast.predict(u)
        ref.predict(u)
        assert_allclose(fast.particles, ref.particles, rtol=1e-9, atol=1e-9)
        x = rk4_step(x, u, m_inv, d, 1.0)[0]
    assert fast.resamples == ref.resamples > 5
