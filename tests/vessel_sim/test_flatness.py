"""Flatness-based control of the hovercraft with dynamic extension."""

import numpy as np
import pytest

from fdi_service.models.usv import BETA_CYBERSHIP, flat_reference, usv_dynamics, usv_rk4
from vessel_sim.control.flatness import FlatnessController, SingularControl, fourth_derivative_map


def _harmonic(amp, om, shift):
    amp, om, shift = (np.asarray(a, float) for a in (amp, om, shift))

    def ref(t):
        return tuple(amp * om**k * np.sin(om * t + shift + k * np.pi / 2) for k in range(5))

    return ref


CIRCLE = _harmonic([5.0, 5.0], [0.1, 0.1], [np.pi / 2, 0.0])
EIGHT = _harmonic([5.0, 2.5], [0.05, 0.1], [0.0, 0.0])


def test_fourth_derivative_map_against_finite_differences(rng):
    """x^(4) = f~ + M~ [tau_u''; tau_r] along the extended dynamics, by differencing p'''."""
    from vessel_sim.control.flatness import output_derivatives

    beta = 2.0
    z = np.r_[rng.normal(size=6), 3.0, 0.4]
    a, tau_r = 0.3, -0.2
    f, m = fourth_derivative_map(z, beta)

    def zdot(zz):
        x6 = usv_dynamics(zz[:6], np.array([zz[6], tau_r]), beta)
        return np.r_[x6, zz[7], a]

    h = 1e-6
    d3p = output_derivatives(z + h * zdot(z), beta)[2]
    d3m = output_derivatives(z - h * zdot(z), beta)[2]
    np.testing.assert_allclose((d3p - d3m) / (2 * h), f + m @ [a, tau_r], rtol=1e-6, atol=1e-8)
    assert np.linalg.det(m) == pytest.approx(z[6] + beta * z[3], rel=1e-12)


@pytest.mark.parametrize(
    ("ref", "beta", "bound"),
    [(CIRCLE, 15.0, 1e-6), (EIGHT, 15.0, 1e-3), (CIRCLE, BETA_CYBERSHIP, 1e-6)],
)
def test_flatness_control_tracks(ref, beta, bound):
    dt = 0.01
    ctrl = FlatnessController(beta=beta, lam=0.5)
    p, dp, ddp, dddp, _ = ref(0.0)
    x = flat_reference(p, dp, ddp, dddp, beta) + np.array([0.3, -0.3, 0.05, 0, 0, 0])
    ctrl.start(x, dp, ddp)
    errs = []
    for k in range(20000):
        u = ctrl.control(x, ref(k * dt), dt)
        x = usv_rk4(x, u, beta, dt)
        errs.append(x[:2] - ref((k + 1) * dt)[0])
    errs = np.array(errs)
    assert np.sqrt(np.mean(errs[10000:] ** 2)) < bound
    assert np.abs(errs[-1]).max() < 2 * bound


def test_singularity_guard():
    ctrl = FlatnessController(beta=15.0)
    x = np.array([0, 0, 0, 1.0, 0, 0])
    ctrl.z = np.array([-15.0, 0.0])  # S = tau_u + beta u = 0
    with pytest.raises(SingularControl, match="S = tau_u"):
        ctrl.control(x, CIRCLE(0.0), 0.01)


@pytest.mark.slow
def test_dfnkf_estimates_and_compensates_a_yaw_disturbance():
    """A yaw-moment disturbance: the DFNKF sees it in the flat coordinates, and compensating
    with its estimate cuts the tracking error."""
    from vessel_sim.references import HOVERCRAFT_PATHS
    from vessel_sim.usv_tracking import simulate_flat

    circle = HOVERCRAFT_PATHS[0]
    rmse = {
        c: float(np.sqrt(np.mean(simulate_flat(circle, compensate=c).rmse(5000)[:2] ** 2)))
        for c in (False, True)
    }
    assert rmse[True] < 0.1 * rmse[False]  # measured: 2.5 m without, 0.03 m with
    assert rmse[True] < 0.05  # [m]
    smooth = simulate_flat(circle, steps=6000, disturbance_noise=(1e-6, 1e-4))
    err = smooth.d_hat[3000:] - smooth.d_flat[3000:]
    signal = np.sqrt(np.mean(smooth.d_flat[3000:] ** 2))
    assert np.sqrt(np.mean(err**2)) < 0.5 * signal  # the estimate follows the disturbance


@pytest.mark.parametrize(
    "system", [pytest.param("ship-pf", marks=pytest.mark.slow), "usv-hinf", "hovercraft-flat"]
)
def test_fleet_sim_plot_writes_pngs(tmp_path, system):
    import subprocess
    import sys

    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "vessel_sim",
            "plot",
            "--system",
            system,
            "--path",
            "eight",
            "--steps",
            "300",
            "--out",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    files = r.stdout.split()
    assert len(files) >= 3
    for f in files:
        with open(f, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
