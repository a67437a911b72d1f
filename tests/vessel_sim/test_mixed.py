"""The mixed fleet: hovercraft and USVs beside the ships, their controllers and local EKFs."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from fdi_service.models.hinf_kf import HInfinityFilterError
from fdi_service.models.kalman import GridKalmanFilters
from fdi_service.models.usv import usv_dynamics, usv_parameters, usv_rk4_step
from fdi_service.schema import FaultCommand
from vessel_sim.fleet import FleetConfig
from vessel_sim.mixed import MixedConfig, MixedFleet


def test_usv_step_jacobian_against_finite_differences(rng):
    beta = np.array([0.2, 0.7])
    x = rng.normal(0, 1, (2, 6)) * [100, 100, 1, 1.5, 0.2, 0.02]
    tau = rng.normal(0, 1e-2, (2, 2))
    _, f = usv_rk4_step(x, tau, beta, 1.0)
    eps = np.array([1e-3, 1e-3, 1e-6, 1e-5, 1e-5, 1e-7])
    for j in range(6):
        e = np.zeros(6)
        e[j] = eps[j]
        num = (usv_rk4_step(x + e, tau, beta, 1.0)[0] - usv_rk4_step(x - e, tau, beta, 1.0)[0]) / (
            2 * eps[j]
        )
        assert_allclose(f[..., j], num, rtol=1e-6, atol=1e-8)


def test_usv_parameters_are_the_ship_form_of_eq_10_119():
    p = usv_parameters(0.3)
    assert p.d22 / p.m22 == 0.3 and p.m11 == p.m33 == 1.0
    x = np.array([0.0, 0.0, 0.4, 1.2, 0.1, 0.01])
    f = usv_dynamics(x, np.array([0.02, 0.001]), 0.3)
    assert_allclose(f[4], -1.2 * 0.01 - 0.3 * 0.1)  # v' = -u r - beta v


@pytest.fixture(scope="module")
def run():
    """1500 steps of 2 ships, 4 hovercraft and 4 USVs, seed 1 (8 s)."""
    fleet = MixedFleet(FleetConfig(ships=2, seed=1))
    nis: dict[int, list[float]] = {}
    err: dict[str, list[np.ndarray]] = {"hovercraft": [], "usv": []}
    ids: dict[int, set[int]] = {}
    for k in range(1500):
        r = fleet.step()
        for e in r.estimates:
            ids.setdefault(e.filter_id, set()).update(e.ship_ids.tolist())
            if k > 200 and e.ship_ids.size:
                s = np.linalg.solve(e.innovation_cov, e.innovation[..., None])[..., 0]
                nis.setdefault(e.filter_id, []).extend(np.sum(e.innovation * s, axis=1))
        for g, (_, v0) in zip(fleet.groups, fleet.offsets, strict=True):
            d = r.eta[v0 : v0 + g.n, :2] - r.eta_ref[v0 : v0 + g.n, :2]
            err[g.kind].append(np.hypot(d[:, 0], d[:, 1]))
    return fleet, nis, {k: np.array(v) for k, v in err.items()}, ids


@pytest.mark.parametrize(
    "kind, rmse, peak, final", [("hovercraft", 0.5, 1.5, 1.0), ("usv", 0.25, 0.6, 0.5)]
)
def test_flatness_and_hinf_controllers_track_under_random_accelerations(
    run, kind, rmse, peak, final
):
    """Position error [m] after the first 300 s on 800 m figure-eights at 1-1.8 m/s, with
    random surge and yaw accelerations; the controllers act once per second."""
    err = run[2][kind][300:]
    assert np.sqrt(np.mean(err**2)) < rmse
    assert err.max() < peak
    assert err[-1].max() < final


def test_hinf_controller_reports_the_attenuation_it_used(run):
    fleet = run[0]
    rho = [c.rho_used for c in fleet.groups[1].hinf]
    assert all(np.isfinite(rho)) and min(rho) > 0


def test_usv_filters_are_consistent(run):
    """Mean NIS of the USV-model EKFs on healthy tracks: 3 (chi2 with 3 dof), within 6 sd of
    the mean of ~5,000 samples."""
    nis = run[1]
    for l in range(4, 12):
        assert 2.8 < np.mean(nis[l]) < 3.2, (l, np.mean(nis[l]))


def test_each_class_is_tracked_by_its_own_filters(run):
    ids = run[3]
    assert sorted(ids) == list(range(12))
    assert set().union(*(ids[l] for l in range(4))) == {0, 1}
    assert set().union(*(ids[l] for l in range(4, 8))) == {2, 3, 4, 5}
    assert set().union(*(ids[l] for l in range(8, 12))) == {6, 7, 8, 9}


def test_descriptors_say_which_model_each_filter_runs():
    fleet = MixedFleet(FleetConfig(ships=2), MixedConfig(hovercraft=1, usvs=2, beta=0.25))
    ds = fleet.descriptors()
    assert [d.filter_id for d in ds] == list(range(12))
    assert {d.n_filters for d in ds} == {12}
    assert [d.model_kind for d in ds] == ["ship3dof"] * 4 + ["usv"] * 8
    assert ds[5].filter_kind.startswith("ekf-usv") and ds[9].filter_kind.startswith("hinf-kf")
    assert ds[5].cell_centre == ds[1].cell_centre and ds[9].cell_centre == ds[1].cell_centre
    assert ds[7].parameters["d22"] == 0.25 and ds[7].parameters["m22"] == 1.0
    assert fleet.n_vessels == 5


def test_faults_go_to_the_filter_named():
    fleet = MixedFleet(FleetConfig(ships=2), MixedConfig(hovercraft=1, usvs=1))

    def cmd(l, param, at=3.0):
        return FaultCommand(fleet="default", filter_id=l, param=param, change=0.1, at=at)

    assert fleet.inject(cmd(2, "d11")).accepted
    ack = fleet.inject(cmd(9, "d22"))
    assert ack.accepted and ack.start_step == 3 and "usv" in ack.message
    bad = fleet.inject(cmd(9, "d11"))
    assert not bad.accepted and "d22" in bad.message
    assert not fleet.inject(cmd(12, "d22")).accepted
    for _ in range(4):
        fleet.step()
    usv = fleet.groups[1].filters
    assert_allclose(usv.beta, [0.2, 0.22, 0.2, 0.2])  # filter 9 = the USVs' filter of cell 1
    assert_allclose(fleet.groups[0].filters.beta, 0.2)
    assert fleet.ships.filters.d[2, 0, 0] == pytest.approx(1.1 * fleet.cfg.vessel.d11)


def _usv_banks(theta, rng):
    cfg = FleetConfig()
    args = ([usv_parameters(0.2)] * 2, 3, np.eye(6) * 1e-6, cfg.measurement_noise(), 1.0)
    kf = GridKalmanFilters(*args, engine="numpy", model="usv")
    hinf = GridKalmanFilters(*args, engine="numpy", model="usv", theta=theta)
    x = np.zeros((3, 6))
    x[:, 0:2] = rng.normal(0, 50, (3, 2))
    x[:, 3] = 1.5
    return kf, hinf, x


@pytest.mark.parametrize("theta", [0.0, 0.1])
def test_grid_hinf_kalman_filter_is_the_kf_at_theta_zero_and_wider_above(rng, theta):
    """Against the Joseph-form EKF: equal at theta = 0 (Eqs. 10.158-10.159 reduce to the
    Kalman filter), a larger innovation covariance for theta > 0 (the robust filter's P is
    an upper bound of the KF's)."""
    kf, hinf, x = _usv_banks(theta, rng)
    cov = np.ones((2, 3), bool)
    tau = np.array([[0.01, 0.0, 0.001]] * 3)
    for _ in range(30):
        z = x[None, :, :3] + rng.normal(0, 1, (2, 3, 3)) * [1, 1, 0.003]
        a, b = kf.step(z, tau, cov), hinf.step(z, tau, cov)
        x = usv_rk4_step(x, tau[:, [0, 2]], 0.2, 1.0)[0]
    m = a.tracked
    if theta == 0:
        assert_allclose(b.y_pred[m], a.y_pred[m], rtol=1e-9, atol=1e-9)
        assert_allclose(b.innovation_cov[m], a.innovation_cov[m], rtol=1e-9, atol=1e-12)
    else:
        gap = b.innovation_cov[m] - a.innovation_cov[m]
        assert np.all(np.linalg.eigvalsh(gap) > -1e-12)
        assert np.trace(gap, axis1=1, axis2=2).min() > 0


def test_grid_hinf_kalman_filter_refuses_a_theta_that_breaks_positivity(rng):
    _, hinf, x = _usv_banks(50.0, rng)
    cov = np.ones((2, 3), bool)
    z = np.broadcast_to(x[None, :, :3], (2, 3, 3)).copy()
    hinf.step(z, np.zeros((3, 3)), cov)  # tracks start
    with pytest.raises(HInfinityFilterError, match="not positive definite"):
        hinf.step(z, np.zeros((3, 3)), cov)


def test_a_usv_without_a_feasible_riccati_solution_holds_its_last_gain():
    """Where no rho up to rho_max is feasible (sharp turns of the complex path: 41 of 32,000
    vessel-steps), the USV keeps its last H-infinity gain instead of stopping the fleet."""
    fleet = MixedFleet(FleetConfig(ships=1), MixedConfig(hovercraft=0, usvs=2))
    for _ in range(5):
        fleet.step()
    group = fleet.groups[1]
    ctrl = group.hinf[0]
    gain = ctrl.gain.copy()
    ctrl.rho = ctrl.rho_max = 1e-3  # nothing is feasible now
    x, x_ref = group.x[0].copy(), group.reference(5.0)[0]
    e = x - x_ref
    e[2] = np.angle(np.exp(1j * e[2]))
    r = fleet.step()
    assert group.riccati_holds == 1  # USV 0 held, USV 1 solved its equation
    assert_allclose(ctrl.gain, gain)
    v0 = fleet.offsets[1][1]
    assert_allclose(r.u[v0, [0, 2]], -gain @ e)  # the input applied and published


@pytest.mark.parametrize("hovercraft, usvs", [(0, 0), (0, 3), (2, 0)])
def test_a_class_may_be_empty(hovercraft, usvs):
    fleet = MixedFleet(FleetConfig(ships=2), MixedConfig(hovercraft=hovercraft, usvs=usvs))
    for _ in range(3):
        r = fleet.step()
    assert len(r.estimates) == 12 and r.eta.shape == (2 + hovercraft + usvs, 3)
    assert len(fleet.descriptors()) == 12
