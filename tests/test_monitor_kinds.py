"""The monitor on what a filter declares: kinematic trackers without input or heading, predict-only
cycles, filters it cannot test (unmonitored, never healthy), calibrations that cannot succeed,
and version-1 batches beside version 2."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from fdi_service.monitor import Monitor, MonitorConfig, Rejected
from fdi_service.schema import (
    EstimateArrays,
    FilterDescriptor,
    decode_estimates,
    encode_estimates,
)
from vessel_sim.ais import AisReports, clean, read_reports
from vessel_sim.fleet import Fleet, FleetConfig
from vessel_sim.replay import Replay, ReplayConfig, sample_path

from .test_schema import _encode_v1


def _run(rp: Replay, cfg: MonitorConfig | None = None) -> tuple[Monitor, list]:
    m = Monitor(cfg or MonitorConfig())
    for d in rp.descriptors():
        m.add_descriptor(d)
    out = []
    while not rp.done:
        for b in rp.step().estimates:
            out += m.ingest(b)
    return m, out


def test_cv_trackers_on_real_traffic_are_calibrated_on_what_they_declare() -> None:
    rp = Replay(clean(read_reports(sample_path())), ReplayConfig(cycle=10.0))
    m, windows = _run(rp)
    fm = m.fleets["replay"]
    assert fm.phase == "monitoring" and fm.unmonitored == {}
    # the step-valued defaults follow the 10 s cycle: 300 s of warm-up, 1500 s of reference
    assert (fm.cfg.warmup, fm.cfg.calibration_steps) == (30, 150)
    cal = fm.calibration
    assert cal is not None and cal.channels == ["x", "y"]
    # no input and no heading: the input and heading regressors are dropped, and listed
    assert any("u_1" in x for x in cal.dropped)
    assert any(x.startswith("bank filters 0, 1, 2, 3:") and "u1_surge" in x for x in cal.dropped)
    # 8 of the 28 body-frame regressors per output: beta, e at k-1, k-2 in the plane
    assert fm.bank.p == 2 * 8 and 0 < cal.p_fused < 7 * 2 * 4 + 8
    assert len(windows) >= 3
    for d in windows:
        assert set(d.status.values()) <= {"healthy", "faulty"}
        assert {b.filter_id for b in d.bank} == {0, 1, 2, 3}
        for c in d.consistency:
            assert c.nme.dof == 2  # two outputs, not three


def _east(mmsi: int, t: np.ndarray, lat: float, lon0: float, every: int = 1) -> list:
    dlon = 3.0 * t / (111_320.0 * np.cos(np.radians(lat)))
    return [
        (mmsi, float(ti), lat, lon0 + float(d))
        for i, (ti, d) in enumerate(zip(t, dlon, strict=True))
        if i % every == 0
    ]


def _reports(rows: list) -> AisReports:
    a = np.array(rows, float)
    n = a.shape[0]
    rng = np.random.default_rng(1)
    return clean(
        AisReports(
            a[:, 0].astype(np.int64),
            a[:, 1],
            a[:, 2] + rng.normal(0, 2e-5, n),
            a[:, 3] + rng.normal(0, 3e-5, n),
            np.full(n, 3.0),
            np.zeros(n),
            np.full(n, np.nan),
            n,
            Counter(),
        )
    )


def test_a_filter_without_traffic_is_unmonitored_never_healthy() -> None:
    t = np.arange(0, 6000, 10.0)
    rows = []
    for i in range(6):  # six ships in the western cell; the eastern one sees none
        rows += _east(100 + i, t, 50.0 + 0.004 * i, -1.3)
    rows += _east(200, np.array([0.0, 10.0]), 50.0, -0.8)  # stretches the grid east
    rp = Replay(_reports(rows), ReplayConfig(cycle=10.0, grid=(1, 2), overlap=0.0))
    m, windows = _run(rp, MonitorConfig(window=500))
    fm = m.fleets["replay"]
    assert fm.phase == "monitoring"
    assert set(fm.unmonitored) == {1} and "no samples" in fm.unmonitored[1]
    assert fm.calibration is not None and fm.calibration.unmonitored == {"1": fm.unmonitored[1]}
    assert windows and all(d.status["1"] == "unmonitored" for d in windows)
    assert fm.health(1).status == "unmonitored"


def test_a_calibration_that_cannot_succeed_fails_once_per_period(caplog) -> None:
    """Too few measured samples: said once per reference period, the fleet retries, and no
    filter is ever reported healthy."""
    t = np.arange(0, 3000, 10.0)
    rows = _east(1, t, 50.0, -1.0, every=9) + _east(2, t[:3], 50.05, -0.9)
    rp = Replay(_reports(rows), ReplayConfig(cycle=10.0, grid=(1, 1)))
    cfg = MonitorConfig(calibration_steps=50, warmup=0, window=200)
    m = Monitor(cfg)
    for d in rp.descriptors():
        m.add_descriptor(d)
    statuses = []
    with caplog.at_level("WARNING"):
        while not rp.done:
            for b in rp.step().estimates:
                m.ingest(b)
                statuses.append(m.fleets["replay"].status[0])
    fm = m.fleets["replay"]
    assert fm.phase == "calibration_failed" and fm.calibration is None
    assert "too few" in (fm.calibration_error or "")
    periods = (rp.n_steps - 5) // 50
    assert 2 <= fm.calibration_failures <= periods
    failed = [
        r for r in caplog.records if "calibration" in r.getMessage() and "failed" in r.getMessage()
    ]
    assert len(failed) == fm.calibration_failures  # once per period, not per step
    assert "healthy" not in statuses and statuses[-1] == "unmonitored"


def test_batches_that_disagree_with_the_descriptor_are_rejected() -> None:
    rp = Replay(clean(read_reports(sample_path())), ReplayConfig(cycle=10.0))
    m = Monitor(MonitorConfig())
    for d in rp.descriptors():
        m.add_descriptor(d)
    n = 2
    wrong = EstimateArrays(
        fleet="replay",
        filter_id=0,
        step=0,
        time=0.0,
        ship_ids=np.arange(n),
        track_age=np.ones(n, np.int64),
        y_pred=np.zeros((n, 3)),
        innovation=np.zeros((n, 3)),
        innovation_cov=np.tile(np.eye(3), (n, 1, 1)),
        u=np.zeros((n, 0)),
        z=np.zeros((n, 3)),
    )
    with pytest.raises(Rejected) as e:
        m.ingest(wrong)
    assert e.value.reason == "bad_channels" and "['x', 'y']" in str(e.value)


def test_version_1_and_version_2_batches_are_monitored_alike() -> None:
    fleet = Fleet(FleetConfig(ships=3))
    m1, m2 = Monitor(MonitorConfig()), Monitor(MonitorConfig())
    for d in fleet.descriptors():
        m1.add_descriptor(d)
        m2.add_descriptor(d)
    for _ in range(400):
        for b in fleet.step().estimates:
            m1.ingest(decode_estimates(_encode_v1(b)))
            m2.ingest(decode_estimates(encode_estimates(b)))
    f1, f2 = m1.fleets["default"], m2.fleets["default"]
    assert f1.samples_seen == f2.samples_seen > 0
    np.testing.assert_array_equal(f1.rings.hy, f2.rings.hy)
    np.testing.assert_array_equal(f1.rings.hw, f2.rings.hw)


def test_ship_slots_never_move_when_ships_come_later() -> None:
    """A ship that appears later with a smaller id gets a new slot at the end: the others'
    slots (the reference's track keys, the twins' states) stay where they were."""
    from fdi_service.monitor.tracks import ShipSlots, TrackRings

    rings = TrackRings(2)
    slots = ShipSlots(rings)
    assert slots.slots(np.array([5, 9])).tolist() == [0, 1]
    rings.hy[:, 1, -1, 0] = 42.0  # ship 9's newest output
    assert slots.slots(np.array([3, 9])).tolist() == [2, 1]
    assert slots.find(np.array([9, 3, 5])).tolist() == [1, 2, 0]
    assert slots.ship_ids.tolist() == [5, 9, 3]
    assert rings.hy[0, 1, -1, 0] == 42.0 and rings.hy.shape[1] == 3
    with pytest.raises(KeyError):
        slots.find(np.array([4]))


@pytest.mark.slow
def test_ct_trackers_and_a_linear_filter_are_monitored() -> None:
    """Kind ct (coordinated turn, EKF) calibrates on real traffic; the CV tracker declared
    as kind linear (its F, H and Q written out) is monitored exactly as kind cv."""
    from fdi_service.models.kinematic import cv_matrices

    reports = clean(read_reports(sample_path()))
    m_ct, windows = _run(Replay(reports, ReplayConfig(model="ct")))
    fm = m_ct.fleets["replay"]
    assert fm.phase == "monitoring" and windows
    assert fm.descriptors[0].model_kind == "ct" and len(fm.descriptors[0].process_noise) == 5

    cv, lin = Replay(reports, ReplayConfig()), Replay(reports, ReplayConfig())
    f, _ = cv_matrices(10.0, 0.01)
    descs = [
        FilterDescriptor.model_validate(
            {
                **d.model_dump(),
                "model_kind": "linear",
                "parameters": {},
                "linear": {"f": f.tolist(), "h": np.eye(2, 4).tolist()},
            }
        )
        for d in lin.descriptors()
    ]
    m_cv, m_lin = Monitor(MonitorConfig()), Monitor(MonitorConfig())
    for a, b in zip(cv.descriptors(), descs, strict=True):
        m_cv.add_descriptor(a)
        m_lin.add_descriptor(b)
    out_cv, out_lin = [], []
    while not cv.done:
        for b in cv.step().estimates:
            out_cv += m_cv.ingest(b)
        for b in lin.step().estimates:
            out_lin += m_lin.ingest(b)
    assert len(out_cv) == len(out_lin) >= 3
    for a, b in zip(out_cv, out_lin, strict=True):
        assert [x.statistic for x in a.bank] == [x.statistic for x in b.bank]
        assert a.status == b.status
