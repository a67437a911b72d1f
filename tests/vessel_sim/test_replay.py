"""The replay: cycles with and without reports, tracks that stop and start anew, cells that
overlap, the two sensor settings and the tracker faults; and the kinematic trackers."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from fdi_service.models.kinematic import KinematicTracker, ct_noise, cv_matrices
from fdi_service.schema import decode_estimates, encode_estimates
from vessel_sim.ais import AisReports, clean, read_reports
from vessel_sim.replay import Replay, ReplayConfig, parse_replay_fault, sample_path


def _reports(rows: list[tuple[int, float, float, float]]) -> AisReports:
    """(mmsi, t [s], lat, lon) rows, 3 m/s due east where not said."""
    a = np.array(rows, float)
    n = a.shape[0]
    return clean(
        AisReports(
            a[:, 0].astype(np.int64),
            a[:, 1],
            a[:, 2],
            a[:, 3],
            np.full(n, 3.0),
            np.zeros(n),
            np.full(n, np.nan),
            n,
            Counter(),
        )
    )


def _east(mmsi: int, t: np.ndarray, lat: float = 50.0, lon0: float = -1.0) -> list:
    dlon = 3.0 * t / (111_320.0 * np.cos(np.radians(lat)))
    return [(mmsi, float(ti), lat, lon0 + float(d)) for ti, d in zip(t, dlon, strict=True)]


def test_predict_only_cycles_and_a_track_that_restarts() -> None:
    t = np.r_[np.arange(0, 600, 20.0), np.arange(1200, 1800, 20.0)]  # silent 600-1200 s
    other = _east(2, np.arange(0, 1800, 10.0), lat=50.02)  # keeps the area's extent
    rp = Replay(_reports(_east(1, t) + other), ReplayConfig(cycle=10.0, grid=(1, 1)))
    seen = []
    while not rp.done:
        for b in rp.step().estimates:
            i = np.nonzero(b.ship_ids == 1)[0]
            if i.size:
                seen.append((b.step, bool(b.measured_mask[i[0]]), int(b.track_age[i[0]])))
                if not b.measured_mask[i[0]]:
                    assert np.all(b.innovation[i[0]] == 0.0)
                    assert np.allclose(b.z[i[0]], b.y_pred[i[0]])
    steps = [s for s, _, _ in seen]
    flags = [m for _, m, _ in seen]
    # one report every other cycle: measured and predict-only cycles alternate
    assert flags[:6] == [False, True, False, True, False, True]
    # silent for longer than max_coast (180 s): the track ends, then starts anew at age 1
    assert max(s for s in steps if s < 100) < 80 and min(s for s in steps if s > 100) >= 120
    restart = next(a for s, _, a in seen if s >= 120)
    assert restart == 1


def test_overlapping_cells_share_a_report_and_radars_do_not() -> None:
    reps = _reports(_east(1, np.arange(0, 2000, 10.0)) + _east(2, np.arange(0, 2000, 10.0), 50.05))
    shared = Replay(reps, ReplayConfig(cycle=10.0, grid=(1, 2), overlap=0.5))
    radar = Replay(reps, ReplayConfig(cycle=10.0, grid=(1, 2), overlap=0.5, radar_noise=20.0))
    for rp in (shared, radar):
        for _ in range(30):
            out = rp.step().estimates
    zs = {b.filter_id: b.z[b.ship_ids == 1] for b in out}
    assert shared.descriptors()[0].measurement_noise[0][0] == pytest.approx(9.0)
    assert radar.descriptors()[0].measurement_noise[0][0] == pytest.approx(9.0 + 400.0)
    both = [z for z in zs.values() if z.size]
    assert len(both) == 2  # the ship is in both (overlapping) cells


def test_batches_are_version_2_with_no_input() -> None:
    rp = Replay(clean(read_reports(sample_path())), ReplayConfig(cycle=10.0))
    d = rp.descriptors()
    assert d[0].model_kind == "cv" and d[0].output_channels == ("x", "y")
    assert d[0].grid.geodetic is not None
    for _ in range(40):
        batches = rp.step().estimates
    b = next(b for b in batches if b.ship_ids.size)
    back = decode_estimates(encode_estimates(b))
    assert back.u.shape == (b.ship_ids.size, 0) and back.innovation_cov.shape[1:] == (2, 2)
    assert back.measured is not None and not back.measured.all()


def test_a_tracker_fault_changes_only_its_cell() -> None:
    reps = clean(read_reports(sample_path()))
    f = parse_replay_fault("filter=1,param=accel_psd,change=x10,at=600")
    nominal, faulty = Replay(reps, ReplayConfig()), Replay(reps, ReplayConfig(faults=[f]))
    diff = np.zeros(nominal.n_filters)
    for _ in range(90):
        for a, b in zip(nominal.step().estimates, faulty.step().estimates, strict=True):
            if a.ship_ids.size:
                diff[a.filter_id] += float(np.abs(a.innovation - b.innovation).sum())
    assert diff[1] > 0 and np.all(np.delete(diff, 1) == 0)
    assert faulty.descriptors()[1].parameters == nominal.descriptors()[1].parameters


def test_fault_kinds_parse_with_their_units() -> None:
    q = parse_replay_fault("filter=2,kind=q_scale,change=10,at=60")
    assert (q.param, q.factor, q.sensor, q.label) == (
        "q_scale",
        10.0,
        False,
        "filter 2: q_scale x10",
    )
    assert parse_replay_fault("filter=2,kind=r_scale,change=x0.25").factor == 0.25
    assert parse_replay_fault("filter=2,kind=r_scale,change=-75%").factor == pytest.approx(0.25)
    b = parse_replay_fault("sensor=3,kind=bias_x,change=5")
    assert (b.sensor, b.filter_id, b.factor, b.label) == (True, 3, 5.0, "sensor 3: bias_x 5 m")
    assert parse_replay_fault("sensor=0,kind=latency,change=20").label == "sensor 0: latency 20 s"
    old = parse_replay_fault("filter=1,param=accel_psd,change=x10")
    assert (old.param, old.factor, old.sensor) == ("accel_psd", 10.0, False)


def _cycles(cfg: ReplayConfig, n: int) -> list:
    rp = Replay(clean(read_reports(sample_path())), cfg)
    return [rp.step().estimates for _ in range(n)]


def _diff(a: list, b: list, field: str) -> np.ndarray:
    """Per cell, the summed absolute difference of a batch field over the cycles."""
    out = np.zeros(len(a[0]))
    for ca, cb in zip(a, b, strict=True):
        for x, y in zip(ca, cb, strict=True):
            if x.ship_ids.size:
                out[x.filter_id] += float(np.abs(getattr(x, field) - getattr(y, field)).sum())
    return out


def test_tuning_faults_change_only_their_filter() -> None:
    nominal = _cycles(ReplayConfig(), 60)
    for kind in ("q_scale", "r_scale"):
        f = parse_replay_fault(f"filter=2,kind={kind},change=10,at=100")
        faulty = _cycles(ReplayConfig(faults=[f]), 60)
        d = _diff(nominal, faulty, "innovation_cov")
        assert d[2] > 0 and np.all(np.delete(d, 2) == 0), kind


def test_sensor_faults_reach_the_cells_that_use_the_sensor() -> None:
    # one shared feed: its bias moves every cell's plots
    shared = _cycles(ReplayConfig(), 40)
    biased = _cycles(ReplayConfig(faults=[parse_replay_fault("sensor=0,kind=bias_x,change=5")]), 40)
    d = _diff(shared, biased, "z")
    assert np.all(d[[l for l in range(len(d)) if shared[-1][l].ship_ids.size]] > 0)
    for ca, cb in zip(shared, biased, strict=True):
        for x, y in zip(ca, cb, strict=True):
            m = x.measured_mask
            np.testing.assert_allclose(y.z[m, 0] - x.z[m, 0], 5.0, atol=1e-9)  # 5 m east
            np.testing.assert_allclose(y.z[m, 1], x.z[m, 1], atol=1e-9)
    # independent radars: cell 3's radar only
    radar = ReplayConfig(radar_noise=20.0)
    clean_r = _cycles(radar, 40)
    for spec in ("sensor=3,kind=bias_y,change=-8", "sensor=3,kind=latency,change=30"):
        f = parse_replay_fault(spec)
        d = _diff(clean_r, _cycles(ReplayConfig(radar_noise=20.0, faults=[f]), 40), "z")
        assert d[3] > 0 and np.all(d[:3] == 0), spec
    # dropout: cell 3 loses about that share of its reports, the others none
    lost = _cycles(
        ReplayConfig(
            radar_noise=20.0, faults=[parse_replay_fault("sensor=3,kind=dropout,change=0.5")]
        ),
        40,
    )
    n3 = sum(int(c[3].measured_mask.sum()) for c in clean_r)
    m3 = sum(int(c[3].measured_mask.sum()) for c in lost)
    assert 0.4 * n3 < m3 < 0.6 * n3
    assert [int(c[0].measured_mask.sum()) for c in clean_r] == [
        int(c[0].measured_mask.sum()) for c in lost
    ]


def test_a_sensor_fault_names_an_existing_sensor() -> None:
    reps = clean(read_reports(sample_path()))
    with pytest.raises(ValueError, match="the only sensor is the feed, sensor=0"):
        Replay(reps, ReplayConfig(faults=[parse_replay_fault("sensor=2,kind=bias_x,change=5")]))
    with pytest.raises(ValueError, match="the grid has 4 cells"):
        Replay(
            reps,
            ReplayConfig(
                radar_noise=20.0, faults=[parse_replay_fault("sensor=7,kind=bias_x,change=5")]
            ),
        )


@pytest.mark.parametrize(
    "spec, message",
    [
        ("filter=1,param=d11,change=x2", "filter fault is one of"),
        ("filter=1,param=ts,change=x0", "factor must be > 0"),
        ("filter=1,param=ts,change=x2,at=inf", "at must be finite"),
        ("filter=1,param=ts", "needs filter=L or sensor=C"),
        ("filter=1,sensor=1,kind=bias_x,change=5", "needs filter=L or sensor=C"),
        ("filter=1,param=ts,change=x2,at=10,end=5", "end must be"),
        ("filter=1,kind=q_scale,change=0", "factor must be > 0"),
        ("filter=1,kind=r_scale,change=abc", "is not x<factor>"),
        ("sensor=1,kind=q_scale,change=5", "sensor fault's kind is one of"),
        ("sensor=1,kind=dropout,change=1.5", "share of reports, 0-1"),
        ("sensor=1,kind=latency,change=-2", "latency >= 0"),
        ("sensor=1,kind=bias_x,change=nan", "must be finite"),
    ],
)
def test_bad_fault_specs(spec: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        parse_replay_fault(spec)


def test_kinematic_trackers() -> None:
    """CV: one cycle of the textbook filter; CT: a circle is predicted exactly."""
    f, q = cv_matrices(10.0, 0.01)
    assert f[0, 2] == 10.0 and q[0, 0] == pytest.approx(0.01 * 1000 / 3)
    trk = KinematicTracker("cv", 10.0, q, 9.0 * np.eye(2))
    x, p = trk.initial(np.array([[0.0, 0.0]]), np.array([3.0]), np.array([0.0]))
    xn, pn, out = trk.step(x, p, np.array([[1.0, 0.0]]), np.array([True]))
    s = p[0, :2, :2] + 9.0 * np.eye(2)
    k = p[0][:, :2] @ np.linalg.inv(s)
    xu = x[0] + k @ np.array([1.0, 0.0])
    np.testing.assert_allclose(xn[0], f @ xu)
    np.testing.assert_allclose(out.innovation_cov[0], s)
    qct = ct_noise(10.0, 0.01, 1e-6)
    ct = KinematicTracker("ct", 10.0, qct, np.diag([9.0, 9.0, 0.01]), course=True)
    x0 = np.array([[0.0, 0.0, 5.0, 0.0, 0.01]])
    xn, _ = ct.transition(x0)
    r = 5.0 / 0.01
    np.testing.assert_allclose(xn[0, :2], [r * np.sin(0.1), r * (1 - np.cos(0.1))], rtol=1e-9)
    y, h = ct.measure(x0)
    assert y.shape == (1, 3) and h[0, 2, 3] == 1.0


def test_replay_of_a_file_in_every_format(tmp_path: Path) -> None:
    """The generic reader's rows go through the same replay."""
    lines = ["mmsi,time,lat,lon,sog,cog"]
    for t in range(0, 1200, 10):
        lines.append(f"7,{t},50.0,{-1.0 + 3.0 * t / 71_600:.6f},5.8,90")
        lines.append(f"8,{t + 3},50.02,{-1.0 + 2.0 * t / 71_600:.6f},3.9,90")
    p = tmp_path / "g.csv"
    p.write_text("\n".join(lines) + "\n")
    rp = Replay(clean(read_reports(p)), ReplayConfig(cycle=10.0))
    n = 0
    while not rp.done:
        n += sum(b.ship_ids.size for b in rp.step().estimates)
    assert rp.n_steps == 121 and n > 150  # cycles 0 .. 120 hold 0 .. 1203 s


def test_fault_commands_reach_the_replay_with_their_kind() -> None:
    from fdi_service.schema import FaultCommand

    reps = clean(read_reports(sample_path()))
    nominal, rp = Replay(reps, ReplayConfig(fleet="f")), Replay(reps, ReplayConfig(fleet="f"))
    for _ in range(10):
        nominal.step(), rp.step()
    ack = rp.inject(FaultCommand(fleet="f", kind="r_scale", filter_id=2, change=4.0))
    assert ack.accepted and ack.message == "filter 2: r_scale x4 from 100 s"
    assert ack.start_step == 10
    late = rp.inject(FaultCommand(fleet="f", kind="dropout", sensor_id=0, change=0.5, at=5000))
    assert late.accepted and late.message == "sensor 0: dropout 0.5 of reports from 5000 s"
    a, b = nominal.step().estimates, rp.step().estimates
    assert np.abs(a[2].innovation_cov - b[2].innovation_cov).max() > 0
    assert all(np.array_equal(a[l].innovation_cov, b[l].innovation_cov) for l in (0, 1, 3))
    for cmd, message in [
        (FaultCommand(fleet="f", filter_id=1, param="d11", change=0.01), "have no d11"),
        (FaultCommand(fleet="f", kind="bias_psi", sensor_id=0, change=0.01), "have no bias_psi"),
        (FaultCommand(fleet="f", kind="bias_x", sensor_id=2, change=5.0), "sensor=0"),
        (FaultCommand(fleet="f", kind="q_scale", filter_id=9, change=5.0), "grid has 4 cells"),
        (FaultCommand(fleet="g", kind="q_scale", filter_id=1, change=5.0), "runs fleet 'f'"),
        (FaultCommand(fleet="f", kind="q_scale", filter_id=1, change=5.0, at=10, end=20), "end"),
    ]:
        ack = rp.inject(cmd)
        assert not ack.accepted and message in ack.message, ack.message
