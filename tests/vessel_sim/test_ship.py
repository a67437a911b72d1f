import numpy as np
import pytest
from numpy.testing import assert_allclose

from fdi_service.models.ship import (
    CYBERSHIP_II,
    SUPPLY_VESSEL,
    dynamics,
    jacobian,
    rk4_step,
    rotation,
)
from vessel_sim.control.feedback_linearization import FeedbackLinearizingController
from vessel_sim.references import make_paths


@pytest.fixture(params=[SUPPLY_VESSEL, CYBERSHIP_II], ids=["supply", "cybership"])
def vessel(request):
    p = request.param
    return p, np.linalg.inv(p.mass_matrix()), p.damping_matrix()


def _states(rng, n=5):
    x = np.concatenate(
        [
            rng.uniform(-100, 100, (n, 2)),
            rng.uniform(-4, 4, (n, 1)),
            rng.normal(0, 1, (n, 2)),
            rng.normal(0, 0.02, (n, 1)),
        ],
        axis=1,
    )
    return x


def _fd(f, x, h):
    out = []
    for j in range(x.shape[-1]):
        xp, xm = x.copy(), x.copy()
        xp[..., j] += h[j]
        xm[..., j] -= h[j]
        out.append((f(xp) - f(xm)) / (2 * h[j]))
    return np.stack(out, axis=-1)


def test_jacobian_against_finite_differences(rng, vessel):
    p, m_inv, d = vessel
    x = _states(rng)
    u = rng.normal(0, 1, (5, 3)) * np.array([p.m11, p.m22, p.m33]) * 1e-3
    h = np.array([1e-3, 1e-3, 1e-6, 1e-6, 1e-6, 1e-8])
    fd = _fd(lambda xx: dynamics(xx, u, m_inv, d), x, h)
    assert_allclose(jacobian(x, u, m_inv, d), fd, rtol=1e-5, atol=1e-9)


def test_rk4_jacobian_against_finite_differences(rng, vessel):
    p, m_inv, d = vessel
    x = _states(rng)
    u = rng.normal(0, 1, (5, 3)) * np.array([p.m11, p.m22, p.m33]) * 1e-3
    _, f = rk4_step(x, u, m_inv, d, 1.0, with_jacobian=True)
    h = np.array([1e-3, 1e-3, 1e-6, 1e-6, 1e-6, 1e-8])
    fd = _fd(lambda xx: rk4_step(xx, u, m_inv, d, 1.0)[0], x, h)
    assert_allclose(f, fd, rtol=1e-5, atol=1e-8)


def test_earth_frame_model_matches_design_matrices(rng, vessel):
    """J eta_ddot + (C + F) eta_dot = u with J, C, F of docs/corrections.md (C22 sign)."""
    p, m_inv, d = vessel
    x = _states(rng, 1)[0]
    u = rng.normal(size=3) * np.array([p.m11, p.m22, p.m33]) * 1e-3
    psi, r = x[2], x[5]
    s, c = np.sin(psi), np.cos(psi)
    j = np.array(
        [
            [p.m11 * c * c + p.m22 * s * s, (p.m11 - p.m22) * s * c, -p.m23 * s],
            [(p.m11 - p.m22) * s * c, p.m11 * s * s + p.m22 * c * c, p.m23 * c],
            [-p.m23 * s, p.m23 * c, p.m33],
        ]
    )
    rr = rotation(np.array(psi))
    rdot = r * np.array([[-s, -c, 0], [c, -s, 0], [0, 0, 0]])
    cmat = rr @ p.mass_matrix() @ rdot.T  # Eq. 10.14
    assert_allclose(cmat[0, 0], r * (p.m22 - p.m11) * s * c, atol=1e-9 * p.m11)
    assert_allclose(cmat[1, 1], r * (p.m11 - p.m22) * s * c, atol=1e-9 * p.m11)
    f = np.array(
        [
            [p.d11 * c * c + p.d22 * s * s, (p.d11 - p.d22) * s * c, -p.d23 * s],
            [(p.d11 - p.d22) * s * c, p.d11 * s * s + p.d22 * c * c, p.d23 * c],
            [-p.d32 * s, p.d32 * c, p.d33],
        ]
    )
    eta_ddot = dynamics(x[None], u[None], m_inv, d)[0, 3:]
    assert_allclose(j @ eta_ddot + (cmat + f) @ x[3:], u, rtol=1e-9, atol=1e-9 * abs(u).max())


@pytest.mark.parametrize("kind", ["circle", "eight", "complex"])
def test_controller_tracks_reference(kind):
    """Feedback linearisation (Eq. 10.18) drives the tracking error to zero (Eq. 10.20)."""
    p = SUPPLY_VESSEL
    rng = np.random.default_rng(1)
    paths = make_paths(kind, 4, centre=(0, 0), size=700, rng=rng)
    ctrl = FeedbackLinearizingController.critically_damped(p.mass_matrix(), p.damping_matrix())
    eta, eta_dot, _ = paths.pose(0.0)
    x = np.concatenate([eta + np.array([20.0, -15.0, 0.1]), eta_dot], axis=1)
    m_inv, d = np.linalg.inv(p.mass_matrix()), p.damping_matrix()
    bias = np.array([1e4, -1e4, 1e6])
    errs = []
    for k in range(1500):
        ed, edd, eddd = paths.pose(float(k))
        tau = ctrl.earth_force(x, ed, edd, eddd, bias)  # disturbance compensated
        noise = rng.normal(0, 1, (4, 3)) * np.array([4e3, 4e3, 2e5])
        for _ in range(4):
            x, _j = rk4_step(x, tau + bias + noise, m_inv, d, 0.25)
        errs.append(np.hypot(*(x[:, :2] - paths.pose(float(k + 1))[0][:, :2]).T))
    errs = np.array(errs)
    assert errs[0].max() > 5.0  # started off the path
    assert np.sqrt(np.mean(errs[300:] ** 2)) < 1.0  # steady-state RMSE [m]
    assert errs[-1].max() < 2.0  # final error [m]
