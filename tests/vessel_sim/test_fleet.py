import numpy as np
import pytest
from numpy.testing import assert_allclose

from fdi_service.schema import FaultCommand, parse_change
from vessel_sim.faults import fault_command, parse_fault_spec
from vessel_sim.fleet import Fleet, FleetConfig, reported_poses
from vessel_sim.grid import Grid


def test_grid_ids_row_major():
    g = Grid(rows=2, cols=3, cell_size=100.0, origin=(0.0, 0.0), margin=0.0)
    c = g.cell_centres()
    assert_allclose(c[0], [50, 50])  # cell (0, 0) = filter 0, south-west
    assert_allclose(c[1], [150, 50])  # next column
    assert_allclose(c[3], [50, 150])  # next row
    cov = g.covers(np.array([[10.0, 10.0], [290.0, 190.0]]))
    assert cov[:, 0].tolist() == [True, False, False, False, False, False]
    assert cov[:, 1].tolist() == [False, False, False, False, False, True]


def test_parse_fault_specs():
    assert parse_change("0.5%") == pytest.approx(0.005)
    assert parse_change("-1%") == pytest.approx(-0.01)
    assert parse_fault_spec("filter=2,param=d11,change=0.5%,at=1200") == {
        "filter": "2",
        "param": "d11",
        "change": "0.5%",
        "at": "1200",
    }
    with pytest.raises(ValueError):
        parse_fault_spec("filter=2,param=d11")
    with pytest.raises(ValueError):
        parse_change("80%")


def test_healthy_filters_are_consistent():
    """Time-averaged NIS (Eq. 10.190) of every healthy filter near m = 3."""
    f = Fleet(FleetConfig(ships=6, path="eight", seed=3))
    nis = []
    for k in range(1200):
        r = f.step()
        if k < 200:
            continue
        for e in r.estimates:
            nis.append(
                np.einsum(
                    "ni,ni->n",
                    e.innovation,
                    np.linalg.solve(e.innovation_cov, e.innovation[..., None])[..., 0],
                )
            )
    nis = np.concatenate(nis)
    assert abs(nis.mean() - 3.0) < 0.15


def test_fault_changes_only_the_filter_model():
    f = Fleet(FleetConfig(ships=2, seed=1))
    ack = f.inject(FaultCommand(filter_id=2, param="d11", change=0.01, at=5, end=10))
    assert ack.accepted and ack.start_step == 5
    truth_d = f.d_mat.copy()
    for _ in range(6):
        f.step()
    assert f.filters.d[2, 0, 0] == pytest.approx(1.01 * f.cfg.vessel.d11)
    assert f.filters.d[1, 0, 0] == pytest.approx(f.cfg.vessel.d11)
    assert_allclose(f.d_mat, truth_d)
    for _ in range(5):
        f.step()
    assert f.filters.d[2, 0, 0] == pytest.approx(f.cfg.vessel.d11)  # repaired
    bad = f.inject(FaultCommand(filter_id=9, param="d11", change=0.01))
    assert not bad.accepted


def test_fault_specs_of_every_kind_become_commands_or_one_line_errors():
    c = fault_command("filter=2,kind=q_scale,change=x10,at=60", "f")
    assert (c.kind, c.filter_id, c.change, c.at) == ("q_scale", 2, 10.0, 60.0)
    c = fault_command("sensor=1,kind=bias_x,change=5", "f")
    assert (c.kind, c.sensor_id, c.filter_id, c.change) == ("bias_x", 1, None, 5.0)
    assert fault_command("filter=0,param=d11,change=1%", "f").change == pytest.approx(0.01)
    for bad, said in [
        ("filter=1,kind=q_scale,change=-1", "factor"),
        ("filter=1,kind=bias_x,change=3", "sensor_id"),
        ("sensor=1,kind=latency,change=-2", ">= 0"),
        ("filter=1,kind=q_scale,change=2,at=inf", "finite"),
        ("filter=x,kind=q_scale,change=2", "not a number"),
        ("filter=1,param=d11,kind=q_scale,change=2", "param= or kind="),
    ]:
        with pytest.raises(ValueError, match=said):
            fault_command(bad, "f")


def test_noise_faults_scale_one_filters_q_or_r_and_are_repaired():
    f = Fleet(FleetConfig(ships=2, seed=1))
    ack = f.inject(fault_command("filter=1,kind=q_scale,change=10,at=3,end=6", f.cfg.fleet))
    assert ack.accepted and "filter 1: q_scale x10 from step 3 to step 6" in ack.message
    assert f.inject(fault_command("filter=2,kind=r_scale,change=0.25", f.cfg.fleet)).accepted
    for _ in range(4):
        f.step()
    assert f.filters.q_scale.tolist() == [1.0, 10.0, 1.0, 1.0]
    assert f.filters.r_scale.tolist() == [1.0, 1.0, 0.25, 1.0]
    for _ in range(3):
        f.step()
    assert f.filters.q_scale[1] == 1.0  # repaired


def test_sensor_faults_change_what_one_cells_sensor_reports():
    base = Fleet(FleetConfig(ships=3, seed=4))
    biased = Fleet(FleetConfig(ships=3, seed=4))
    ack = biased.inject(fault_command("sensor=2,kind=bias_x,change=5", biased.cfg.fleet))
    assert ack.accepted and ack.message.startswith("sensor 2: bias_x 5 m")
    for _ in range(3):
        a, b = base.step(), biased.step()
    dz = b.z - a.z
    assert_allclose(dz[2, :, 0], 5.0)
    assert_allclose(np.delete(dz, 2, axis=0), 0.0, atol=1e-12)
    assert_allclose(a.eta, b.eta)  # the ships are the same
    # a shared feed is sensor 0, and every filter sees its fault
    shared = Fleet(FleetConfig(ships=3, seed=4, shared_sensors=True))
    assert not shared.inject(fault_command("sensor=2,kind=bias_y,change=5", "default")).accepted
    assert shared.inject(fault_command("sensor=0,kind=bias_psi,change=0.01", "default")).accepted
    # reports of a latency are the poses of that long ago; dropout is refused with why
    late = Fleet(FleetConfig(ships=3, seed=4))
    assert late.inject(fault_command("sensor=1,kind=latency,change=2", "default")).accepted
    poses = []
    for _ in range(6):
        poses.append(late.x[:, :3].copy())
        r = late.step()
    noise = r.z[0] - poses[-1]  # sensor 0 is on time
    assert np.abs(noise[:, :2]).max() < 5.0
    lag = r.z[1] - poses[-3]  # sensor 1 reports the pose of 2 s (2 steps) ago
    assert np.abs(lag[:, :2]).max() < 5.0 and not np.allclose(r.z[1], r.z[0], atol=1e-3)
    ack = late.inject(fault_command("sensor=1,kind=dropout,change=0.5", "default"))
    assert not ack.accepted and "predict-only" in ack.message


def test_reported_poses_interpolate_between_steps():
    hist = np.array([[[0.0, 0.0, 3.1]], [[1.0, 2.0, -3.1]], [[2.0, 4.0, -3.0]]])
    assert_allclose(reported_poses(hist, 0.0, 1.0), [[2.0, 4.0, -3.0]])
    out = reported_poses(hist, 1.5, 1.0)
    assert_allclose(out[:, :2], [[0.5, 1.0]])
    assert abs(abs(out[0, 2]) - np.pi) < 1e-9  # halfway across +-pi, not through 0
    assert_allclose(reported_poses(hist, 9.0, 1.0), hist[0])  # the oldest there is


def test_shared_sensors_feed_every_filter_the_same_measurement():
    shared = Fleet(FleetConfig(ships=3, seed=4, shared_sensors=True))
    own = Fleet(FleetConfig(ships=3, seed=4))
    for _ in range(5):
        a, b = shared.step(), own.step()
    assert_allclose(a.z, np.broadcast_to(a.z[0], a.z.shape))
    assert not np.allclose(b.z, np.broadcast_to(b.z[0], b.z.shape))
    assert_allclose(a.eta, b.eta)  # same seed, same ships: only the sensors differ


def test_forked_filters_start_from_the_source_and_diverge_only_by_model():
    f = Fleet(FleetConfig(ships=3, seed=2))
    for _ in range(30):
        res = f.step()
    nominal = f.cfg.vessel
    fork = f.filters.fork(1, [nominal, nominal.changed("d11", 0.01)])
    assert_allclose(fork.x[0], f.filters.x[1])
    for _ in range(20):
        res = f.step()
        out = fork.step(
            np.repeat(res.z[1][None], 2, axis=0), res.u, np.repeat(res.coverage[1][None], 2, axis=0)
        )
    est = res.estimates[1]
    assert_allclose(out.y_pred[0, est.ship_ids], est.y_pred, atol=1e-9)  # the nominal copy
    assert not np.allclose(out.y_pred[1, est.ship_ids], est.y_pred, atol=1e-6)


def test_cybership_fleet_is_tracked_and_its_filters_consistent():
    """The Froude-scaled CyberShip II setting: ships stay in their 30 m x 30 m area, track
    the eight to millimetres, and the local filters' NIS is near its dof of 3."""
    f = Fleet(FleetConfig.for_vessel("cybership2", ships=6, path="eight", seed=3))
    nis, err = [], []
    for k in range(1000):
        r = f.step()
        if k < 300:
            continue
        err.append(np.sqrt(np.mean(np.sum((r.eta[:, :2] - r.eta_ref[:, :2]) ** 2, axis=1))))
        for e in r.estimates:
            if e.ship_ids.size:
                w = np.linalg.solve(e.innovation_cov, e.innovation[..., None])[..., 0]
                nis.extend(np.sum(e.innovation * w, axis=1))
    assert np.abs(r.eta[:, :2]).max() < 15.0
    assert np.mean(err) < 0.01
    # 95 % band of a mean of ~10^4 chi2(3) draws is +-0.05; the discretised Q adds a little
    assert 2.9 < np.mean(nis) < 3.3
    with pytest.raises(ValueError, match="unknown vessel"):
        FleetConfig.for_vessel("tanker")
