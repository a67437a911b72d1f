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


@pytest.mark.parametrize(
    "spec, message",
    [
        ("filter=1,param=d11,change=x2", "param is one of"),
        ("filter=1,param=ts,change=x0", "factor must be > 0"),
        ("filter=1,param=ts,change=x2,at=inf", "at finite"),
        ("filter=1,param=ts", "needs filter, param, change"),
        ("filter=1,param=ts,change=x2,at=10,end=5", "end must be"),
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
