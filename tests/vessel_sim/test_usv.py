"""The underactuated vessel, its flat reference, H-infinity control and the H-infinity KF."""

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import linalg

from fdi_service.models.hinf_kf import HInfinityFilterError, HInfinityKalmanFilter
from fdi_service.models.usv import (
    BETA_CYBERSHIP,
    flat_reference,
    usv_dynamics,
    usv_jacobians,
    usv_rk4,
)
from vessel_sim.control.hinf import (
    HInfinityController,
    RiccatiInfeasible,
    hinf_riccati,
    smallest_rho,
)


def _circle(t, radius=5.0, w=0.1, beta=15.0):
    c, s = np.cos(w * t), np.sin(w * t)
    p = radius * np.array([c, s])
    dp = radius * w * np.array([-s, c])
    return flat_reference(p, dp, -w * w * p, -w * w * dp, beta)


def _eight(t, size=5.0, w=0.05, beta=15.0):
    ph = np.array([w * t, 2 * w * t])
    amp = np.array([size, size / 2])
    om = np.array([w, 2 * w])
    p = amp * np.sin(ph)
    dp = amp * om * np.cos(ph)
    return flat_reference(p, dp, -(om**2) * p, -(om**2) * dp, beta)


def test_jacobians_against_finite_differences(rng):
    x = rng.normal(size=6)
    tau = rng.normal(size=2)
    a, b = usv_jacobians(x, 0.7)
    eps = 1e-6
    num_a = np.stack(
        [
            (usv_dynamics(x + eps * e, tau, 0.7) - usv_dynamics(x - eps * e, tau, 0.7)) / (2 * eps)
            for e in np.eye(6)
        ],
        axis=1,
    )
    num_b = np.stack(
        [
            (usv_dynamics(x, tau + eps * e, 0.7) - usv_dynamics(x, tau - eps * e, 0.7)) / (2 * eps)
            for e in np.eye(2)
        ],
        axis=1,
    )
    assert_allclose(a, num_a, atol=1e-8)
    assert_allclose(b, num_b, atol=1e-8)


@pytest.mark.parametrize("ref", [_circle, _eight])
def test_flat_reference_obeys_the_unactuated_sway_equation(ref):
    """v' = -u r - beta v must hold along the reference (it has no actuator)."""
    h = 1e-4
    for t in (3.0, 17.0, 40.0):
        x0, xm, xp = ref(t), ref(t - h), ref(t + h)
        v_dot = (xp[4] - xm[4]) / (2 * h)
        assert v_dot == pytest.approx(-x0[3] * x0[5] - 15.0 * x0[4], abs=1e-6)
        pos_dot = (xp[:2] - xm[:2]) / (2 * h)
        assert_allclose(usv_dynamics(x0, np.zeros(2), 15.0)[:2], pos_dot, atol=1e-7)


def test_riccati_solution_and_smallest_rho():
    a, b = usv_jacobians(np.array([0, 0, 0, 1.0, 0, 0]), 15.0)
    q, l = np.eye(6), np.eye(6)
    p = hinf_riccati(a, b, l, q, 1.0, 5.0)
    residual = a.T @ p + p @ a + q - p @ (b @ b.T - l @ l.T / 25.0) @ p
    assert np.abs(residual).max() < 1e-8 * np.abs(p).max()
    rho = smallest_rho(a, b, l, q, 1.0)
    assert rho == pytest.approx(2.37, rel=0.01)  # docs/corrections.md (hinfsyn agrees)
    with pytest.raises(RiccatiInfeasible):
        hinf_riccati(a, b, l, q, 1.0, 0.9 * rho)
    a0, b0 = usv_jacobians(np.zeros(6), 15.0)
    with pytest.raises(RiccatiInfeasible, match="not stabilisable"):
        smallest_rho(a0, b0, l, q, 1.0)


@pytest.mark.parametrize(
    ("ref", "beta", "rho", "bound"),
    [(_circle, 15.0, 5.0, 1e-3), (_eight, 15.0, 5.0, 0.02), (_circle, BETA_CYBERSHIP, 20.0, 0.05)],
)
def test_hinf_control_tracks(ref, beta, rho, bound):
    ctrl = HInfinityController(beta=beta, rho=rho)
    x = ref(0.0, beta=beta) + np.array([0.5, -0.5, 0.1, 0.0, 0.0, 0.0])
    dt, errs = 0.1, []
    for k in range(2000):
        u = ctrl.control(x, ref(k * dt, beta=beta))
        for _ in range(5):
            x = usv_rk4(x, u, beta, dt / 5)
        e = x - ref((k + 1) * dt, beta=beta)
        e[2] = np.angle(np.exp(1j * e[2]))
        errs.append(e)
    errs = np.array(errs)
    rmse = np.sqrt(np.mean(errs[1000:, :2] ** 2))
    assert rmse < bound and np.abs(errs[-1, :2]).max() < 2 * bound


def _textbook_kf(x, p, ys, a, b, us, c, r, q):
    out = []
    for y, u in zip(ys, us, strict=True):
        s = c @ p @ c.T + r
        k = p @ c.T @ np.linalg.inv(s)
        x = x + k @ (y - c @ x)
        p = (np.eye(len(x)) - k @ c) @ p
        out.append(x.copy())
        x = a @ x + b @ u
        p = a @ p @ a.T + q
    return np.array(out)


def test_hinf_kf_with_theta_zero_is_the_kalman_filter(rng):
    n = 4
    a = linalg.expm(0.1 * rng.normal(size=(n, n)))
    b, c = rng.normal(size=(n, 2)), rng.normal(size=(2, n))
    q, r = 0.01 * np.eye(n), 0.1 * np.eye(2)
    ys, us = rng.normal(size=(50, 2)), rng.normal(size=(50, 2))
    ref = _textbook_kf(np.zeros(n), np.eye(n), ys, a, b, us, c, r, q)
    f = HInfinityKalmanFilter(np.zeros(n), np.eye(n), theta=0.0)
    got = []
    for y, u in zip(ys, us, strict=True):
        f.update(y, c, r)
        got.append(f.x.copy())
        f.predict(a, b, u, q)
    assert_allclose(np.array(got), ref, rtol=1e-9, atol=1e-12)
    bad = HInfinityKalmanFilter(np.zeros(n), 100 * np.eye(n), theta=10.0)
    with pytest.raises(HInfinityFilterError, match="step 0"):
        bad.update(ys[0], c, r)


def test_estimation_based_hinf_control_measuring_position_only(rng):
    """Only (x, y) measured (sigma 1 cm); the H-infinity KF reconstructs the rest."""
    beta, dt = 15.0, 0.1
    ctrl = HInfinityController(beta=beta, rho=5.0)
    c = np.zeros((2, 6))
    c[0, 0] = c[1, 1] = 1.0
    r, q = np.eye(2) * 1e-4, np.eye(6) * 1e-6
    x = _circle(0.0)
    f = HInfinityKalmanFilter(x + np.array([0.05, -0.05, 0, 0, 0, 0]), np.eye(6) * 1e-2, theta=0.1)
    errs = []
    for k in range(1500):
        f.update(x[:2] + 0.01 * rng.normal(size=2), c, r)
        u = ctrl.control(f.x, _circle(k * dt))
        a, b = usv_jacobians(f.x, beta)
        big = linalg.expm(np.block([[a, b], [np.zeros((2, 8))]]) * dt)
        f.predict(big[:6, :6], big[:6, 6:], u, q, step=lambda s, v: usv_rk4(s, v, beta, dt))
        for _ in range(5):
            x = usv_rk4(x, u, beta, dt / 5)
        errs.append(x[:2] - _circle((k + 1) * dt)[:2])
    rmse = np.sqrt(np.mean(np.array(errs[500:]) ** 2))
    assert rmse < 0.02  # [m], twice the sensor noise


@pytest.mark.parametrize("index", range(5))
def test_estimation_based_hinf_tracks_the_five_paths(index):
    from vessel_sim.references import HOVERCRAFT_PATHS
    from vessel_sim.usv_tracking import simulate_usv

    run = simulate_usv(HOVERCRAFT_PATHS[index], steps=1000, seed=index)
    rmse = run.rmse(400)
    assert rmse[0] < 0.03 and rmse[1] < 0.03  # [m]; the sensors are good to 1 cm
    final = run.x[-1, :2] - run.x_ref[-1, :2]
    assert np.abs(final).max() < 0.1
    # the first derivatives of the reference match the path (flatness consistency)
    p, dp, *_ = HOVERCRAFT_PATHS[index].derivatives(3.0, 1)
    h = 1e-5
    num = (
        HOVERCRAFT_PATHS[index].derivatives(3.0 + h, 0)[0]
        - HOVERCRAFT_PATHS[index].derivatives(3.0 - h, 0)[0]
    ) / (2 * h)
    np.testing.assert_allclose(dp, num, atol=1e-6)
