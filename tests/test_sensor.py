"""The sensor test: a cell sensor's position bias or latency, found from the other filters
that track the same ships, named and sized; a shared feed said to be untestable."""

from __future__ import annotations

import numpy as np
import pytest

from fdi_service.core.surrogate import HISTORY
from fdi_service.monitor import Monitor, MonitorConfig
from fdi_service.monitor.families.sensor import _explained, sensor_rows
from fdi_service.schema import SensorTestResult
from vessel_sim.faults import fault_command
from vessel_sim.fleet import Fleet, FleetConfig
from vessel_sim.replay import AIS_SIGMA

from .test_tuning import _replay


def _rings(n_filters: int, n_ships: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Output and innovation histories (zero) and report flags (all set)."""
    shape = (n_filters, n_ships, HISTORY + 1, 3)
    return np.zeros(shape), np.zeros(shape), np.ones(shape[:3], bool)


def test_the_scores_are_the_offset_from_the_others_and_its_along_track_part() -> None:
    hy, he, hm = _rings(3, 2)
    hy[:, :, :, 0] = 2.0 * np.arange(-HISTORY, 1)  # every ship moves east at 2 m/s (ts 1 s)
    hy[2, 0, :, 0] += 9.0  # filter 2's output is off too: it does not count, its reports
    he[2, 0, :, 0] -= 9.0  # (output + innovation) are the others'
    he[2, 0, HISTORY - 1, 0] += 3.0  # but one cycle back, 3 m east of the others'
    valid = np.array([[True, True], [True, False], [True, False]])
    h, rate, own, wt, ok = sensor_rows(hy, he, hm, valid, np.ones(3), np.zeros(3))
    assert ok.tolist() == [[True, False], [True, False], [True, False]]  # ship 1: one filter
    assert h[2, 0] == pytest.approx([3.0, 0.0, 0.0, -6.0])  # d = +3 m, -q.d = -2 * 3
    assert h[0, 0] == pytest.approx([-1.5, 0.0, 0.0, 3.0])  # the others see half, opposite
    assert rate[2, 0] == pytest.approx([2.0, 0.0, 0.0]) and wt[2, 0] == pytest.approx([1, 1, 0])
    # the rates are centred differences of the reports k and k-2: the offset at k-1 is
    # in neither (the instrument q is independent of the report the score tests)
    assert own[2, 0] == pytest.approx([2.0, 0.0, 0.0])
    hm[1, 0, HISTORY - 2] = False  # filter 1 had no report of ship 0 two cycles back
    h, rate, own, wt, ok = sensor_rows(hy, he, hm, valid, np.ones(3), np.zeros(3))
    assert not ok[1, 0] and h[2, 0, 0] == pytest.approx(3.0) and h[0, 0, 0] == -3.0


def test_an_angle_is_compared_on_the_circle_and_weighed_by_r() -> None:
    hy, he, hm = _rings(2, 1)
    hy[:, :, :, 2] = 0.01 * np.arange(-HISTORY, 1)  # turning at 0.01 rad/s
    hy[1, :, :, 2] += 2.0 * np.pi  # filter 1 unwrapped its track one turn further
    back = HISTORY - 1  # the scored reports, 0.02 rad apart
    he[0, 0, back, 2] = np.pi - 0.01 - hy[0, 0, back, 2]
    he[1, 0, back, 2] = -np.pi + 0.01 + 2.0 * np.pi - hy[1, 0, back, 2]
    valid = np.ones((2, 1), bool)
    h, rate, own, wt, ok = sensor_rows(hy, he, hm, valid, np.ones(2), np.full(2, 100.0))
    assert h[0, 0, 2] == pytest.approx(100.0 * -0.02) and h[1, 0, 2] == pytest.approx(2.0)
    assert rate[0, 0, 2] == pytest.approx(0.01) and wt[0, 0] == pytest.approx([1, 1, 100])
    assert own[0, 0, 2] == pytest.approx(0.01)
    assert h[0, 0, 3] == pytest.approx(-100.0 * 0.01 * -0.02)  # -(q.d + w q_r d_psi)


def _ships(spec: str | None, steps: int = 1400, **fleet: object) -> list:
    f = Fleet(FleetConfig(ships=10, seed=5, **fleet))  # type: ignore[arg-type]
    if spec:
        assert f.inject(fault_command(spec, "default")).accepted
    m = Monitor(
        MonitorConfig(
            warmup=20, calibration_steps=600, window=1000, sensor_test="on", fused_test=False
        )
    )
    for d in f.descriptors():
        m.add_descriptor(d)
    out: list = []
    for _ in range(steps):
        for b in f.step().estimates:
            out += m.ingest(b)
    return out


@pytest.mark.slow
def test_a_heading_bias_in_a_cell_sensor_is_isolated_named_and_sized() -> None:
    """2 sigma_psi (0.4 deg) in cell 2's heading reports: the 4-dof sensor test of a ship
    filter (it measures psi) names bias_psi and holds the size in its interval."""
    change = float(np.deg2rad(0.4))
    windows = _ships(f"sensor=2,kind=bias_psi,change={change!r},at=800")
    post = [d for d in windows if d.window_start >= 1000]
    assert post
    for d in post:
        assert d.isolated[:1] == [2] and "sensor:2:bias_psi" in d.raised_by, d.raised_by
        s = next(s for s in d.sensor if s.filter_id == 2)
        assert s.dof == 4 and s.bias_psi is not None and s.bias_psi_ci is not None
        assert abs(s.bias_psi - change) < s.bias_psi_ci
        assert "sensor 2: heading bias 0." in d.summary, d.summary


def test_a_biased_cell_sensor_is_isolated_named_and_sized() -> None:
    windows = _ships("sensor=2,kind=bias_x,change=5,at=800")
    post = [d for d in windows if d.window_start >= 800]
    assert post
    for d in post:
        assert d.isolated[:1] == [2] and "sensor:2:bias_x" in d.raised_by, d.raised_by
        s = next(s for s in d.sensor if s.filter_id == 2)
        if d.window_start >= 1000:  # past the filter's transient onto the biased reports
            assert abs(s.bias_x - 5.0) < s.bias_ci[0] and abs(s.bias_y) < s.bias_ci[1]
            assert "sensor 2: 5 m east bias" in d.summary
        # the neighbours' contrasts move too: explained by sensor 2, not isolated
        assert all(s.explained_by == 2 for s in d.sensor if s.exceeded and s.filter_id != 2)
    for d in windows:
        if d.window_end < 800:
            assert not d.alarm


@pytest.mark.slow
def test_a_late_cell_sensor_is_named_as_latency() -> None:
    windows = _ships("sensor=1,kind=latency,change=2,at=800")
    post = [d for d in windows if d.window_start >= 800]
    assert post
    missed = 0
    for d in post:
        assert d.isolated[:1] == [1] and "sensor:1:latency" in d.raised_by, d.raised_by
        s = next(s for s in d.sensor if s.filter_id == 1)
        if d.window_start >= 1000:
            # 95 % intervals: of the 5 windows, two or more miss with probability 0.023;
            # none may be off by more than 1.5 half-widths (2.9 sigma)
            missed += abs(s.latency - 2.0) > s.latency_ci
            assert abs(s.latency - 2.0) < 1.5 * s.latency_ci
            assert f"sensor 1: reports {s.latency:.2g} s late" in d.summary, d.summary
    assert missed <= 1


def test_one_shared_feed_leaves_the_sensor_test_uncalibrated_and_says_why() -> None:
    f = Fleet(FleetConfig(ships=6, seed=5, shared_sensors=True))
    m = Monitor(MonitorConfig(warmup=20, calibration_steps=300, sensor_test="on"))
    for d in f.descriptors():
        m.add_descriptor(d)
    for _ in range(340):
        for b in f.step().estimates:
            m.ingest(b)
    cal = m.fleets["default"].calibration
    assert cal is not None and cal.sensor_untested
    assert all("share one feed" in why for why in cal.sensor_untested.values())


@pytest.mark.slow
def test_a_cell_radars_bias_is_found_on_recorded_traffic() -> None:
    sigma = float(np.hypot(AIS_SIGMA, 20.0))  # the replay's AIS sigma and the radars'
    _, windows = _replay(20.0, f"sensor=2,kind=bias_x,change={2 * sigma:.3g},at=2400")
    post = [d for d in windows if d.window_start >= 2400]
    assert post
    found = [d for d in post if d.isolated[:1] == [2] and "sensor:2:bias_x" in d.raised_by]
    assert len(found) == len(post), [d.raised_by for d in post]
    for d in found:
        s = next(s for s in d.sensor if s.filter_id == 2)
        assert abs(s.bias_x - 2 * sigma) < s.bias_ci[0]


def _fired(l: int, statistic: float, latency: float) -> SensorTestResult:
    return SensorTestResult(
        statistic=statistic,
        dof=3,
        threshold=20.0,
        p_value=0.0,
        alpha=0.001,
        exceeded=True,
        filter_id=l,
        bias_x=0.0,
        bias_y=0.0,
        bias_ci=(1.7, 1.7),
        latency=latency,
        latency_ci=0.5,
        fault_kind="latency",
    )


def test_the_largest_estimate_leads_not_the_largest_statistic() -> None:
    """Measured on the Solent radars (20 s latency in radar 2): the neighbour 3 with more
    shared ships had the larger statistic but the smaller estimate; it is the one explained."""
    out = _explained([_fired(2, 6118.6, 18.7), _fired(3, 7591.1, -17.2)])
    assert [r.explained_by for r in out] == [None, 2]
