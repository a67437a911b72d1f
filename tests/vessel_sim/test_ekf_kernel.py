"""The compiled EKF bank against its numpy reference (GridKalmanFilters engines)."""

import numpy as np
import pytest

from fdi_service.models.kalman import GridKalmanFilters
from fdi_service.models.ship import SUPPLY_VESSEL
from vessel_sim.fleet import FleetConfig


def _banks(n_ships):
    cfg = FleetConfig(ships=n_ships)
    params = [SUPPLY_VESSEL] * 3 + [SUPPLY_VESSEL.changed("d22", 0.01)]
    args = (params, n_ships, cfg.process_noise(), cfg.measurement_noise(), cfg.ts)
    ref, fast = GridKalmanFilters(*args, engine="numpy"), GridKalmanFilters(*args)
    for bank in (ref, fast):  # mistuned filters: Q x10 in filter 1, R x0.25 in filter 2
        bank.set_noise(1, q_scale=10.0)
        bank.set_noise(2, r_scale=0.25)
    return ref, fast


def test_compiled_matches_numpy_with_tracks_starting_and_stopping():
    rng = np.random.default_rng(4)
    ref, fast = _banks(40)
    truth = np.zeros((40, 6))
    truth[:, :2] = rng.normal(0, 200, (40, 2))
    truth[:, 2] = rng.uniform(-np.pi, np.pi, 40)
    truth[:, 3] = 1.5
    starts = stops = 0
    for k in range(150):
        cov = rng.random((4, 40)) < 0.85 if k % 40 else np.ones((4, 40), bool)
        z = truth[None, :, :3] + rng.normal(0, 1, (4, 40, 3)) * [1, 1, 0.01]
        z[..., 2] = np.mod(z[..., 2] + np.pi, 2 * np.pi) - np.pi  # headings near +-pi wrap
        u = rng.normal(0, 1, (40, 3)) * [1e4, 1e4, 1e6]
        before = ref.tracked.copy()
        a, b = ref.step(z, u, cov), fast.step(z, u, cov)
        starts += int((cov & ~before).sum())
        stops += int((before & ~cov).sum())
        np.testing.assert_array_equal(a.tracked, b.tracked)
        np.testing.assert_array_equal(a.track_age, b.track_age)
        m = a.tracked
        for f in ("y_pred", "innovation", "innovation_cov"):
            np.testing.assert_allclose(getattr(b, f)[m], getattr(a, f)[m], rtol=1e-9, atol=1e-9)
        truth[:, 0] += 1.5 * np.cos(truth[:, 2])
        truth[:, 1] += 1.5 * np.sin(truth[:, 2])
    assert starts > 100 and stops > 100  # both paths of the kernel ran
    np.testing.assert_array_equal(ref.tracked, fast.tracked)
    t = ref.tracked
    np.testing.assert_allclose(fast.x[t], ref.x[t], rtol=1e-9, atol=1e-7)
    np.testing.assert_allclose(fast.p[t], ref.p[t], rtol=1e-7, atol=1e-12)


def test_a_filter_runs_its_own_noise_factors():
    ref, _ = _banks(3)
    nominal, _ = _banks(3)
    nominal.set_noise(1)
    nominal.set_noise(2)
    z = np.zeros((4, 3, 3))
    u = np.zeros((3, 3))
    cov = np.ones((4, 3), bool)
    for _ in range(3):
        a, b = ref.step(z, u, cov), nominal.step(z, u, cov)
    r = FleetConfig().measurement_noise()
    # S = P + R: R x0.25 in filter 2; P grows with Q x10 in filter 1; filters 0 and 3 alike
    assert np.all(np.diag(a.innovation_cov[1, 0]) > np.diag(b.innovation_cov[1, 0]))
    np.testing.assert_allclose(a.innovation_cov[0], b.innovation_cov[0])
    assert np.all(
        np.diag(a.innovation_cov[2, 0]) < np.diag(b.innovation_cov[2, 0]) - 0.5 * np.diag(r)
    )
    with pytest.raises(ValueError, match="> 0"):
        ref.set_noise(0, q_scale=0.0)


def test_unknown_engine_is_refused():
    cfg = FleetConfig(ships=1)
    with pytest.raises(ValueError, match="engine"):
        GridKalmanFilters(
            [SUPPLY_VESSEL], 1, cfg.process_noise(), cfg.measurement_noise(), 1.0, engine="gpu"
        )
