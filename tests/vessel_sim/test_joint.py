"""The 12-state ship-and-disturbance model, the radar output, the joint EKF and the PF."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from fdi_service.models.ship import SUPPLY_VESSEL
from vessel_sim.filters.joint import ParticleFilter
from vessel_sim.models.augmented import (
    CoastalRadar,
    augmented_dynamics,
    augmented_jacobian,
    augmented_rk4,
)
from vessel_sim.positioning import PositioningConfig, simulate


def _state(rng):
    x = np.zeros(12)
    x[0:3] = rng.normal(0, [100, 100, 1.0])
    x[3:6] = rng.normal(0, [2e4, 2e4, 1e6])
    x[6:9] = rng.normal(0, [1.0, 1.0, 0.01])
    x[9:12] = rng.normal(0, [10, 10, 1e3])
    return x


def _fd(f, x, eps):
    cols = []
    for j in range(x.size):
        e = np.zeros_like(x)
        e[j] = eps[j]
        cols.append((f(x + e) - f(x - e)) / (2 * eps[j]))
    return np.stack(cols, axis=-1)


EPS = np.array([1e-3, 1e-3, 1e-6, 1.0, 1.0, 100.0, 1e-5, 1e-5, 1e-7, 1e-2, 1e-2, 1.0])


def test_augmented_jacobians_against_finite_differences(rng):
    p = SUPPLY_VESSEL
    m_inv, d = np.linalg.inv(p.mass_matrix()), p.damping_matrix()
    u = np.array([5e4, -3e4, 2e6])
    for _ in range(3):
        x = _state(rng)
        num = _fd(lambda y: augmented_dynamics(y, u, m_inv, d), x, EPS)
        assert_allclose(augmented_jacobian(x, u, m_inv, d), num, rtol=1e-5, atol=1e-12)
        _, f = augmented_rk4(x, u, m_inv, d, 1.0, with_jacobian=True)
        num = _fd(lambda y: augmented_rk4(y, u, m_inv, d, 1.0)[0], x, EPS)
        assert_allclose(f, num, rtol=1e-5, atol=1e-9)


def test_radar_output_jacobian_against_finite_differences(rng):
    radar = CoastalRadar(plane_distance=2500.0, plane_angle=0.7, point=(12.0, -3.0))
    x = _state(rng)
    num = _fd(radar.measure, x, EPS)
    assert_allclose(radar.jacobian(x), num, rtol=1e-6, atol=1e-9)


def test_systematic_resampling_keeps_the_weights():
    radar = CoastalRadar()
    pf = ParticleFilter(
        SUPPLY_VESSEL,
        np.eye(6) * 1e-6,
        np.eye(4),
        1.0,
        radar,
        np.zeros(6),
        np.eye(6),
        1000,
        roughening=0.0,
    )
    w = np.linspace(1, 3, pf.n)
    w /= w.sum()
    pf.particles[:, 0] = np.arange(pf.n)
    pf.logw = np.log(w)
    pf.resample()
    counts = np.bincount(pf.particles[:, 0].astype(int), minlength=pf.n)
    assert counts.sum() == pf.n
    assert np.all(np.abs(counts - pf.n * w) < 1.0 + 1e-9)  # systematic: within one copy


@pytest.mark.parametrize("kind", ["ekf", "pf"])
def test_positioning_tracks_and_estimates_the_disturbance(kind):
    cfg = PositioningConfig(filter=kind, steps=900, n_particles=1000, seed=3)
    r = simulate(cfg)
    est = r.estimation_error()[300:]
    track = r.tracking_error()[300:]
    d_err = (r.d_hat - r.d)[300:].mean(axis=0)
    assert np.sqrt(np.mean(est[:, :2] ** 2)) < 0.5  # [m], sensors 1 m
    assert np.sqrt(np.mean(track[:, :2] ** 2)) < 1.0  # [m]
    assert np.all(np.abs(d_err) < 0.2 * np.abs(cfg.disturbance))


@pytest.mark.slow
def test_grid_particle_filters_publish_consistent_estimates():
    """Healthy PF local filters: NIS near 3 and prediction error near the KF's."""
    from vessel_sim.fleet import Fleet, FleetConfig

    out = {}
    for kind in ("kf", "pf"):
        f = Fleet(FleetConfig(ships=4, seed=3, local_filter=kind))
        nis, err = [], []
        for k in range(500):
            r = f.step()
            if k <= 250:
                continue
            for e in r.estimates:
                if e.ship_ids.size:
                    w = np.linalg.solve(e.innovation_cov, e.innovation[..., None])[..., 0]
                    nis.append(np.mean(np.sum(e.innovation * w, axis=1)))
                    err.append(np.mean(np.abs(e.y_pred[:, :2] - r.eta[e.ship_ids, :2])))
        out[kind] = (float(np.mean(nis)), float(np.mean(err)))
    assert 2.5 < out["pf"][0] < 3.6
    assert out["pf"][1] < 2 * out["kf"][1] + 0.05
