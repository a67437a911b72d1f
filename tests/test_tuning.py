"""The tuning test: its scores, its calibration on recorded traffic (thin filters left to
the bank, never reported healthy by a test that did not run) and a mistuned tracker found."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fdi_service.core.noise_fit import misfit_bound
from fdi_service.monitor import Monitor, MonitorConfig
from fdi_service.monitor.families.tuning import LAMBDA, MIN_SHIPS, long_lag, tuning_scores
from fdi_service.monitor.sums import TrackCounts
from fdi_service.monitor.tracks import WLAG, TrackRings
from vessel_sim.ais import clean, read_reports
from vessel_sim.replay import Replay, ReplayConfig, parse_replay_fault, sample_path

from .test_monitor_kinds import _run


def test_scores_are_the_log_nis_the_lag_one_cosine_log_det_s_and_the_long_lag_cosine() -> None:
    w = np.array([[3.0, 4.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    prev = np.array([[-3.0, -4.0, 0.0], [0.0, 2.0, 0.0], [1.0, 0.0, 0.0]])
    logdet = np.array([1.0, 2.0, 3.0])
    far = np.array([[0.0, 0.0, 5.0], [2.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    h = tuning_scores(w, prev, np.array([True, True, False]), logdet, far)
    assert h[0] == pytest.approx([np.log(25.0), -1.0, 1.0, 0.0])  # reversed; far orthogonal
    assert h[1] == pytest.approx([0.0, 0.0, 2.0, 1.0])  # orthogonal; far aligned
    assert h[2, 1] == 0.0 and h[2, 3] == 0.0 and np.isfinite(h[2, 0])  # |w| = 0 floored


def test_the_long_lag_sum_weighs_lag_j_by_lambda_to_j_minus_2_over_the_unbroken_run() -> None:
    hist = np.ones((2, WLAG - 1, 3))  # lags 2 .. WLAG
    has = np.zeros((2, WLAG - 1), bool)
    has[0] = True
    has[1, :2] = True  # lags 2 and 3 only
    a = long_lag(hist, has)
    full = (1.0 - LAMBDA ** (WLAG - 1)) / (1.0 - LAMBDA)
    assert a[0] == pytest.approx([full] * 3) and a[1] == pytest.approx([1.0 + LAMBDA] * 3)


def test_the_rings_keep_each_tracks_log_det_s() -> None:
    rings = TrackRings(1)
    rings.grow(2, np.arange(2))
    s = np.array([np.diag([4.0, 9.0, 1.0]), np.diag([1.0, 1.0, 1.0])])
    rings.push(0, np.arange(2), 0, np.zeros((2, 3)), np.ones((2, 3)), s, np.zeros((2, 3)))
    assert rings.logdet[0] == pytest.approx([np.log(36.0), 0.0])
    assert rings.hw[0, 0, -1] == pytest.approx([0.5, 1.0 / 3.0, 1.0])


def test_track_counts_add_over_blocks() -> None:
    a = TrackCounts.of(np.array([0, 0, 3]))
    b = TrackCounts.of(np.array([1, 3, 3, 3, 5]))
    total = a + b
    assert total.counts.tolist() == [2, 1, 0, 4, 0, 1]
    assert total.sq == pytest.approx((4 + 1 + 16 + 1) / 8)
    assert TrackCounts(np.zeros(0, np.int64)).sq == 0.0
    # with sums of the rows: they add per slot too
    c = TrackCounts.of(np.array([2, 0]), np.array([[1.0, 2.0], [3.0, 4.0]]))
    d = TrackCounts.of(np.array([0]), np.array([[10.0, 10.0]]))
    assert (c + d).sums is not None and (c + d).sums.tolist() == [[13, 14], [0, 0], [1, 2]]
    assert (c + a).sums is None  # counts alone where one side has no sums


def _replay(radar: float | None, fault: str | None) -> tuple[Monitor, list]:
    cfg = ReplayConfig(cycle=10.0, radar_noise=radar, seed=0)
    rp = Replay(
        clean(read_reports(sample_path())),
        dataclasses.replace(cfg, faults=[parse_replay_fault(fault)] if fault else []),
    )
    return _run(rp)


def test_the_tuning_test_runs_where_the_reference_holds_enough_ships() -> None:
    m, windows = _replay(None, None)
    fm = m.fleets["replay"]
    assert fm.tuning_on and fm.phase == "monitoring"
    tuned = set(fm.tuning.cals)
    # the Solent sample's busy cells (~70 ships) are tested; the thin ones (10-13 ships)
    # are left to the bank test, with the reason, and are not unmonitored
    assert tuned == {2, 3}
    for l in {0, 1}:
        assert f"(it needs {MIN_SHIPS}" in fm.tuning.failures[l]
    assert fm.unmonitored == {}
    cal = fm.calibration
    assert cal is not None and [cal.lag_depth_tuning[l] >= 0 for l in (2, 3)] == [True, True]
    # the bank's variance follows the windows' track lengths (kinematic trackers)
    assert all(c.between is not None for c in fm.bank.cals.values())
    assert windows
    for d in windows:
        assert {t.filter_id for t in d.tuning} == tuned
        for t in d.tuning:
            lo, hi = t.size_ratio_ci
            # 8 dof: the four scores and their contrasts with the CV tracker's nominal twin
            assert lo < t.size_ratio < hi and t.lag1_ci > 0 and t.dof == 8
            assert t.s_ratio_ci[0] < t.s_ratio < t.s_ratio_ci[1]
    health = fm.health(2)
    assert health.tuning is not None and health.tuning.filter_id == 2


@pytest.mark.parametrize(
    "radar",
    [pytest.param(None, id="shared AIS", marks=pytest.mark.slow), pytest.param(20.0, id="radars")],
)
def test_a_tenfold_process_noise_in_one_tracker_is_found(radar: float | None) -> None:
    _, windows = _replay(radar, "filter=2,param=accel_psd,change=x10,at=2400")
    post = [d for d in windows if d.window_start >= 2400]
    assert post
    fired = [d for d in post if any(r.startswith("tuning:2") for r in d.raised_by)]
    # every window after the onset (the shared feed: 1.00 of 36 in the benchmark)
    assert len(fired) == len(post), [d.raised_by for d in post]
    for d in fired:
        assert d.isolated[0] == 2
        t = next(t for t in d.tuning if t.filter_id == 2)
        # a higher gain: a larger S, anti-correlated innovations
        assert t.s_ratio_ci[0] > 1.0 and t.lag1 + t.lag1_ci < 0.0
        if radar is not None:
            # and smaller against that S (with the shared feed the traffic moves the size
            # of every filter's innovations far more: 5-8 times the reference's)
            assert t.size_ratio_ci[1] < 1.0
    for d in windows:
        assert not any(r.startswith("tuning:3") for r in d.raised_by)


@pytest.mark.parametrize(
    ("radar", "kind", "factor"),
    [
        (None, "q_scale", 10.0),
        pytest.param(None, "q_scale", 0.1, marks=pytest.mark.slow),
        (None, "r_scale", 4.0),
        pytest.param(None, "r_scale", 0.25, marks=pytest.mark.slow),
        pytest.param(20.0, "r_scale", 0.25, marks=pytest.mark.slow),
    ],
    ids=["shared Qx10", "shared Qx0.1", "shared Rx4", "shared Rx0.25", "radars Rx0.25"],
)
def test_a_mistuned_tracker_is_named_and_its_factor_estimated(
    radar: float | None, kind: str, factor: float
) -> None:
    """R x0.25 with the shared feed hardly moves the tracker's own scores (its S is the
    ships' motion between reports): the contrasts with the nominal twin find it."""
    _, windows = _replay(radar, f"filter=2,kind={kind},change={factor},at=2400")
    post = [d for d in windows if d.window_start >= 2400]
    assert post
    for d in post:
        # raised with the noise named, isolated, and the factor's interval holds the truth
        assert f"tuning:2:{kind}" in d.raised_by and d.isolated[0] == 2, d.raised_by
        t = next(t for t in d.tuning if t.filter_id == 2)
        assert t.noise_kind == kind and t.noise_scale_ci is not None
        assert t.noise_scale_ci[0] < factor < t.noise_scale_ci[1]
        assert t.noise_misfit is not None and t.noise_misfit < misfit_bound(t.dof)
        name = {"q_scale": "process", "r_scale": "measurement"}[kind]
        assert f"filter 2: {name} noise x" in d.summary
    for d in windows:  # the healthy filter's estimate holds 1, and names nothing
        t = next(t for t in d.tuning if t.filter_id == 3)
        assert t.noise_kind is None and t.noise_scale_ci is not None
        assert t.noise_scale_ci[0] < 1.0 < t.noise_scale_ci[1]


def test_the_ship_models_run_the_tuning_test_only_when_asked() -> None:
    from vessel_sim.fleet import Fleet, FleetConfig

    def run(cfg: MonitorConfig):
        fleet = Fleet(FleetConfig(ships=4, path="eight", seed=5))
        m = Monitor(cfg)
        for d in fleet.descriptors():
            m.add_descriptor(d)
        for _ in range(400):
            for b in fleet.step().estimates:
                m.ingest(b)
        return next(iter(m.fleets.values()))

    base = dict(warmup=20, calibration_steps=200, window=200, fused_test=False)
    fm = run(MonitorConfig(**base))
    assert fm.phase == "monitoring" and not fm.tuning_on and fm.tuning.cals == {}
    on = run(MonitorConfig(**base, tuning="on"))
    # asked for: the simulator's ships are alike, so no traffic variance and no floor on
    # the ships a reference holds (4 here)
    assert on.tuning_on and set(on.tuning.cals) == set(range(on.n_filters))
    assert all(c.between is None for c in on.tuning.cals.values())
    assert on.latest is not None and {t.filter_id for t in on.latest.tuning} == set(on.tuning.cals)
    assert on.unmonitored == {}


@pytest.mark.slow
@pytest.mark.parametrize(("kind", "change"), [("r_scale", 0.25), ("q_scale", 10.0)])
def test_a_ship_filters_noise_is_named_and_sized(kind: str, change: float) -> None:
    """On the simulator's ship fleet (the compiled EKF's noise twins), R x0.25 or Q x10 in
    filter 1 after the reference: raised as that kind, the factor's interval holding the
    true one. Q x10 changes S by 5 % there, as R x1.06 would: the long-lag score tells them
    apart (a gain too high leaves a negative correlation at every lag)."""
    from vessel_sim.faults import fault_command
    from vessel_sim.fleet import Fleet, FleetConfig

    fleet = Fleet(FleetConfig(ships=10, seed=5))
    assert fleet.inject(
        fault_command(f"filter=1,kind={kind},change={change:g},at=800", "default")
    ).accepted
    m = Monitor(
        MonitorConfig(warmup=20, calibration_steps=600, window=1000, tuning="on", fused_test=False)
    )
    for d in fleet.descriptors():
        m.add_descriptor(d)
    windows = []
    for _ in range(1400):
        for b in fleet.step().estimates:
            windows += m.ingest(b)
    post = [d for d in windows if d.window_start >= 800]
    assert post
    for d in post:
        assert f"tuning:1:{kind}" in d.raised_by
        t = next(t for t in d.tuning if t.filter_id == 1)
        assert t.noise_scale_ci is not None and t.noise_scale_ci[0] < change < t.noise_scale_ci[1]
