"""Actuator model (10.11), allocation and saturation, and the fleet driven through it."""

import dataclasses

import numpy as np
from numpy.testing import assert_allclose

from vessel_sim.fleet import Fleet, FleetConfig
from vessel_sim.models.actuators import ActuatorModel


def test_allocation_reproduces_feasible_forces_and_saturates():
    act = ActuatorModel()
    tau = np.array([[2e5, 5e4, 1e6], [1e5, -2e4, -3e6]])
    u, produced = act.allocate(tau, np.array([1.5, 0.5]))
    assert np.all(np.abs(u) <= np.asarray(act.limits) + 1e-12)
    assert_allclose(produced, tau, rtol=1e-9)
    u, produced = act.allocate(np.array([5e6, 0.0, 0.0]), 1.0)  # beyond the surge limit
    assert produced[0] == np.float64(act.max_surge())
    assert np.all(np.abs(u[:2]) == 1.0)


def test_rudders_lose_authority_at_low_speed():
    """The same yaw moment needs far larger rudder angles when the ship is slow."""
    act = ActuatorModel()
    yaw = np.array([0.0, 0.0, 2e6])
    slow, _ = act.allocate(yaw, 0.0)
    fast, _ = act.allocate(yaw, 3.0)
    assert np.max(np.abs(slow[3:])) > 10 * np.max(np.abs(fast[3:]))


def _tracking_rmse(cfg: FleetConfig, steps: int = 900) -> float:
    fleet = Fleet(cfg)
    err = []
    for _ in range(steps):
        r = fleet.step()
        e = r.eta[:, :2] - r.eta_ref[:, :2]
        err.append(np.hypot(e[:, 0], e[:, 1]))
    return float(np.sqrt(np.mean(np.square(err[300:]))))


def test_fleet_through_actuators_tracks_and_limits_show():
    base = FleetConfig(ships=4, seed=2)
    ideal = _tracking_rmse(base)
    real = _tracking_rmse(dataclasses.replace(base, actuators=True))
    assert real < 2 * ideal + 1.0  # [m] the actuators can follow the controller
    fleet = Fleet(dataclasses.replace(base, actuators=True))
    fleet.actuators = ActuatorModel(k_prop=2e4, k_thruster=1e4, k_rudder=1e4)  # undersized
    err = []
    for _ in range(900):
        r = fleet.step()
        err.append(np.hypot(*(r.eta[:, :2] - r.eta_ref[:, :2]).T))
    weak = float(np.sqrt(np.mean(np.square(err[300:]))))
    assert weak > 3 * real
    assert np.any(np.abs(fleet.actuator_settings) >= np.asarray(fleet.actuators.limits) - 1e-12)
