import numpy as np
import pytest
from numpy.testing import assert_allclose

from fdi_service.schema import FaultCommand, parse_change
from vessel_sim.faults import parse_fault_spec
from vessel_sim.fleet import Fleet, FleetConfig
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
