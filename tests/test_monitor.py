"""The monitor on the in-process fleet: alignment, bookkeeping, calibration, isolation."""

import dataclasses

import numpy as np
import pytest
from scipy import stats

from clients.cli import print_diagnosis
from fdi_service.core.null import MIN_WINDOWS, LearnedNull
from fdi_service.monitor import FleetMonitor, Monitor, MonitorConfig, Rejected
from fdi_service.monitor.alignment import CONFIRM_STEPS
from fdi_service.monitor.reference import kept_ships
from fdi_service.schema import FaultCommand
from vessel_sim.fleet import Fleet, FleetConfig


def _run(fleet, mon, steps, *, shuffle=None):
    out = []
    for _ in range(steps):
        est = fleet.step().estimates
        if shuffle is not None:
            shuffle.shuffle(est)
        for e in est:
            out.extend(mon.ingest(e))
    return out


@pytest.fixture
def small():
    cfg = MonitorConfig(window=1200, calibration_steps=800, warmup=300)
    fleet = Fleet(FleetConfig(ships=6, path="eight", seed=5))
    mon = Monitor(cfg)
    for d in fleet.descriptors():
        mon.add_descriptor(d)
    return fleet, mon


def test_alignment_rejects_bad_input(small):
    fleet, mon = small
    r0 = fleet.step().estimates
    for e in r0:
        mon.ingest(e)
    with pytest.raises(Rejected) as late:
        mon.ingest(r0[0])  # step 0 already processed
    r1 = fleet.step().estimates
    mon.ingest(r1[0])
    with pytest.raises(Rejected) as dup:
        mon.ingest(r1[0])
    with pytest.raises(Rejected) as unknown:
        mon.ingest(dataclasses.replace(r1[1], filter_id=17))  # not in the grid
    with pytest.raises(Rejected) as fleetless:
        mon.ingest(dataclasses.replace(r1[1], fleet="elsewhere"))
    assert [e.value.reason for e in (late, dup, unknown, fleetless)] == [
        "late_step",
        "duplicate",
        "unknown_filter",
        "unknown_fleet",
    ]


def test_missing_filter_does_not_stall(small):
    fleet, mon = small
    fm = mon.fleets["default"]
    for _ in range(10):
        for e in fleet.step().estimates:
            if e.filter_id != 3:  # filter 3 is silent
                mon.ingest(e)
    assert fm.last_processed >= 10 - 1 - fm.cfg.max_delay_steps
    assert fm.phase == "calibrating"


@pytest.mark.slow
def test_calibrates_and_tests_out_of_order_batches(small):
    fleet, mon = small
    fleet.inject(FaultCommand(filter_id=1, param="d11", change=0.02, at=1500))
    diags = _run(fleet, mon, 2700, shuffle=np.random.default_rng(0))
    fm = mon.fleets["default"]
    assert fm.calibration is not None and fm.calibration.reference_steps == (300, 1099)
    before = [d for d in diags if d.window_end < 1500]
    after = [d for d in diags if d.window_start >= 1500]
    assert before and not any(d.alarm for d in before)
    assert after and all(d.isolated[:1] == [1] for d in after)
    assert "bank:1" in after[0].raised_by
    assert after[0].status["1"] == "faulty"


def test_restarted_source_resumes(small):
    fleet, mon = small
    fm = mon.fleets["default"]
    for _ in range(200):
        for e in fleet.step().estimates:
            mon.ingest(e)
    # one stale batch (a replay, a delayed duplicate) is dropped and resets nothing
    old = Fleet(FleetConfig(ships=6, path="eight", seed=6)).step().estimates[0]
    with pytest.raises(Rejected) as exc:
        mon.ingest(old)
    assert exc.value.reason == "stale_step" and fm.restarts == 0
    for e in fleet.step().estimates:  # the stream goes on: that filter is not restarting
        mon.ingest(e)
    # nor does one batch from far ahead make every real step late
    ahead = fleet.step().estimates
    jump = dataclasses.replace(ahead[2], step=ahead[2].step + 10**6)
    with pytest.raises(Rejected) as exc:
        mon.ingest(jump)
    assert exc.value.reason == "future_step"
    for e in ahead:
        mon.ingest(e)
    assert fm.last_processed >= ahead[0].step - fm.cfg.max_delay_steps
    restarted = Fleet(FleetConfig(ships=6, path="eight", seed=6))
    rejected = 0
    for _ in range(20):
        for e in restarted.step().estimates:
            try:
                mon.ingest(e)
            except Rejected:
                rejected += 1
    assert fm.restarts == 1
    # the first CONFIRM_STEPS steps, but for the last filter's last: the restart's evidence
    assert rejected == CONFIRM_STEPS * fm.n_filters - 1
    assert fm.last_processed >= 20 - 1 - fm.cfg.max_delay_steps


@pytest.mark.slow
def test_sliding_windows_agree_with_tumbling_ones():
    """A sliding window that coincides with a tumbling one gives the same statistics."""
    out = {}
    for stride in (None, 300):
        fleet = Fleet(FleetConfig(ships=6, path="eight", seed=5))
        mon = Monitor(MonitorConfig(window=1200, calibration_steps=800, warmup=300, stride=stride))
        for d in fleet.descriptors():
            mon.add_descriptor(d)
        out[stride] = _run(fleet, mon, 1700)
    tumbling, sliding = out[None], out[300]
    assert len(tumbling) == 3 and len(sliding) == 9
    assert [d.window_end for d in sliding] == list(range(1299, 1700, 50))
    for t, s in zip(tumbling, sliding[::4], strict=True):
        assert (s.window_start, s.window_end, s.n_samples) == (t.window_start, t.window_end, 1200)
        assert s.global_.statistic == pytest.approx(t.global_.statistic, rel=1e-6)
        assert [b.statistic for b in s.bank] == pytest.approx(
            [b.statistic for b in t.bank], rel=1e-6
        )
    with pytest.raises(ValueError, match="divide"):
        Monitor(MonitorConfig(window=1200, stride=500)).add_descriptor(fleet.descriptors()[0])


@pytest.mark.slow
def test_physical_parameter_test_names_the_parameter():
    """Twins of each filter: the d11 test of the faulty filter fires and estimates ~ +2 %."""
    fleet = Fleet(FleetConfig(ships=6, path="eight", seed=5))
    fleet.inject(FaultCommand(filter_id=1, param="d11", change=0.02, at=1500))
    mon = Monitor(MonitorConfig(window=1200, calibration_steps=800, warmup=300, physical=True))
    for d in fleet.descriptors():
        mon.add_descriptor(d)
    diags = _run(fleet, mon, 2700)
    after = [d for d in diags if d.window_start >= 1500]
    assert len(after) == 6 and all(len(d.physical) == 4 * 9 for d in diags)
    for d in after:
        d11 = next(p for p in d.physical if p.filter_id == 1 and p.param == "d11")
        assert d11.exceeded
        # cross-filter contrasts, step-down: the healthy filters are re-tested without filter 1
        assert d11.controls == [0, 2, 3] and d.isolated == [1]
        assert all(1 not in p.controls for p in d.physical if p.filter_id != 1)
        assert abs(d11.delta - 0.02) < max(2 * d11.delta_ci, 0.005)
        assert max((p for p in d.physical if p.filter_id == 1), key=lambda p: p.statistic) == d11
        assert "filter 1: d11 off by +" in d.summary
    others = [p for d in diags for p in d.physical if p.filter_id != 1]
    # 27 tests x 9 windows sharing 3/4 of alpha / 2 per window: 0.03 false alarms expected
    assert sum(p.exceeded for p in others) <= 1
    assert any(r.startswith("physical:1:d11") for d in after for r in d.raised_by)
    # the levels (weighted Bonferroni): the family's alpha / 2, spent where the window sees a
    # 0.5 % change -- d11 gets more than alpha / 72, d22 (ships barely sway) less
    for d in diags:
        lv = {(p.filter_id, p.param): p.alpha for p in d.physical}
        assert sum(lv.values()) == pytest.approx(0.005, rel=1e-9)
        assert all(lv[l, "d11"] > 0.01 / 72 > lv[l, "d22"] for l in range(4))
    # uniform levels, on the same sums: alpha / 72 each, and the fault still named
    fm = mon.fleets["default"]
    fm.cfg = dataclasses.replace(fm.cfg, physical_levels="uniform")
    d = fm.diagnose(fm.windows.blocks[-1])
    assert [p.alpha for p in d.physical] == pytest.approx([0.01 / 72] * 36)
    assert d.isolated == [1] and "filter 1: d11 off by +" in d.summary
    # each filter on its own score: wider intervals, the same decision
    with_contrast = {(p.filter_id, p.param): p.delta_ci for p in d.physical}
    fm.cfg = dataclasses.replace(fm.cfg, physical_contrast=False)
    d = fm.diagnose(fm.windows.blocks[-1])
    assert all(p.controls == [] for p in d.physical) and d.isolated == [1]
    own = {(p.filter_id, p.param): p.delta_ci for p in d.physical}
    # narrower with the contrasts; only by 6 % with this short reference (800 steps x 6
    # ships), whose contrasts keep at least half their lag-0 variance (core.lsa floor)
    assert own[1, "d11"] > with_contrast[1, "d11"]
    assert fm.physical.contrasts[1, None].cal.floor == pytest.approx(0.50, abs=0.01)
    # detectability: a d11 change of 2 % is well above what these windows resolve; the
    # windows before the onset say what they could have seen
    assert all(
        0 < d11.detectable < 0.02
        for d11 in (
            next(p for p in d.physical if p.filter_id == 1 and p.param == "d11") for d in after
        )
    )
    before = [d for d in diags if d.window_end < 1500]
    assert before and all("detects (90 %) changes of at least" in d.summary for d in before)


def test_physical_test_without_contrasts_where_filters_copy_each_other():
    """One sensor for every filter: healthy filters are copies, contrasts are refused."""
    fleet = Fleet(FleetConfig(ships=6, path="eight", seed=5, shared_sensors=True))
    mon = Monitor(MonitorConfig(window=1200, calibration_steps=800, warmup=300, physical=True))
    for d in fleet.descriptors():
        mon.add_descriptor(d)
    diags = _run(fleet, mon, 1300)
    assert diags and mon.fleets["default"].physical.contrasts == {}
    assert all(p.controls == [] for d in diags for p in d.physical)


def test_armax_cross_check_flags_a_wrong_descriptor():
    """The descriptor's exact ARMAX form agrees with the fitted one unless it is wrong."""
    fleet = Fleet(FleetConfig(ships=6, path="eight", seed=5))
    descs = fleet.descriptors()
    params = dict(descs[2].parameters)
    params["d11"] *= 1.3  # filter 2 claims a model it does not run
    descs[2] = descs[2].model_copy(update={"parameters": params})
    mon = Monitor(MonitorConfig(window=1200, calibration_steps=800, warmup=300))
    for d in descs:
        mon.add_descriptor(d)
    _run(fleet, mon, 1110)
    cal = mon.fleets["default"].calibration
    assert cal is not None and [a.filter_id for a in cal.armax] == [0, 1, 2, 3]
    assert [a.agrees for a in cal.armax] == [True, True, False, True]
    for a in cal.armax:
        assert len(a.denominator) == 7 and a.denominator[0] == pytest.approx(1.0)
        assert 0.5 < a.surge_speed < 2.0


def test_steps_wait_for_a_filter_whose_descriptor_is_late():
    """Batches that overtook their descriptor are replayed later without being late."""
    fleet = Fleet(FleetConfig(ships=4, path="eight", seed=5))
    descs = fleet.descriptors()
    mon = Monitor(MonitorConfig(window=1200, calibration_steps=800, warmup=300))
    for d in descs[:3]:
        mon.add_descriptor(d)
    held = []
    for _ in range(20):
        for e in fleet.step().estimates:
            if e.filter_id == 3:
                with pytest.raises(Rejected, match="no descriptor"):
                    mon.ingest(e)
                held.append(e)  # what the bus keeps as an orphan
            else:
                mon.ingest(e)
    fm = mon.fleets["default"]
    assert fm.last_processed == -1  # nothing processed without filter 3
    mon.add_descriptor(descs[3])
    _, rejected = mon.ingest_many(held)  # the bus's replay: no batch is late
    assert rejected == [] and fm.last_processed == 19


@pytest.mark.slow
def test_fused_test_off_keeps_the_alarm_family_and_a_capped_reference_keeps_whole_tracks():
    fleet = Fleet(FleetConfig(ships=8, path="eight", seed=5))
    fleet.inject(FaultCommand(filter_id=2, param="d11", change=0.02, at=1300))
    base = MonitorConfig(window=1000, calibration_steps=800, warmup=300)
    mons = {
        "on": Monitor(base),
        "off": Monitor(dataclasses.replace(base, fused_test=False)),
        "capped": Monitor(dataclasses.replace(base, reference_samples=3000)),
    }
    for m in mons.values():
        for d in fleet.descriptors():
            m.add_descriptor(d)
    out: dict[str, list] = {k: [] for k in mons}
    for _ in range(1800):
        for e in fleet.step().estimates:
            for k, m in mons.items():
                out[k].extend(m.ingest(e))
    on, off, capped = out["on"], out["off"], out["capped"]
    assert len(on) == len(off) >= 4
    for a, b in zip(on, off, strict=True):
        assert b.global_ is None and not b.sensitivity and not b.minmax
        assert [r.statistic for r in a.bank] == pytest.approx([r.statistic for r in b.bank])
        assert a.isolated == b.isolated
    assert any(d.isolated[:1] == [2] for d in off if d.window_end > 1300)
    cal = {k: m.fleets["default"].calibration for k, m in mons.items()}
    assert cal["off"].p_fused == 0 and cal["on"].p_fused > 0
    # the capped reference kept about 3000 of its 6400 fused samples, whole tracks of a
    # subset of ships, and still sizes its windows by the whole fleet's samples per step
    assert 1000 < cal["capped"].n_samples < 6400 == cal["on"].n_samples
    assert cal["capped"].window_steps == pytest.approx(cal["on"].window_steps)
    assert len(capped) == len(on)


def test_kept_ships_is_a_fixed_fraction_of_the_fleet():
    ids = np.arange(10_000, dtype=np.int64)
    keep = kept_ships(ids, 0.3)
    assert abs(keep.sum() - 3000) < 4 * np.sqrt(10_000 * 0.3 * 0.7)
    assert (kept_ships(ids[::-1], 0.3) == keep[::-1]).all()  # by id, not by position
    assert kept_ships(ids, 1.0).all()


def _eight(cfg, steps):
    """Six ships on the figure-eight (seed 5) through a monitor for ``steps`` steps."""
    fleet = Fleet(FleetConfig(ships=6, path="eight", seed=5))
    mon = Monitor(cfg)
    for d in fleet.descriptors():
        mon.add_descriptor(d)
    return fleet, mon, _run(fleet, mon, steps)


@pytest.mark.slow
def test_fused_test_is_validated_before_it_may_raise_alarms():
    cfg = MonitorConfig(
        window=1200,
        calibration_steps=800,
        warmup=300,
        fused_alarm=True,
        fused_validation_steps=600,
        fused_learning_steps=900,
    )
    fleet, mon, diags = _eight(cfg, 2500)
    fm = mon.fleets["default"]
    assert fm.calibration is not None
    end = fm.calibration.reference_steps[1]
    pending = [d for d in diags if d.fused_scale is None]
    validated = [d for d in diags if d.fused_scale is not None]
    assert pending and validated and diags == pending + validated
    # the window that completes the period is the first to end 600 steps after the reference
    assert pending[-1].step_end - end >= 600 > pending[-2].step_end - end
    assert not any("global" in d.raised_by for d in pending)
    ratios = [d.global_.statistic / d.global_.dof for d in pending if d.global_ and not d.alarm]
    assert [d.fused_ratio for d in pending if not d.alarm] == pytest.approx(ratios)
    assert validated[0].fused_scale == pytest.approx(max(1.0, np.mean(ratios)))
    # then the factor keeps learning from the alarm-free windows (their unscaled ratios),
    # up to fused_learning_steps after the reference, and stays fixed after
    for prev, d in zip(validated, validated[1:], strict=False):
        assert prev.global_ is not None and d.global_ is not None
        if prev.fused_null == "chi2":
            assert prev.fused_ratio == pytest.approx(
                prev.global_.statistic * prev.fused_scale / prev.global_.dof
            )
        if not prev.alarm and prev.step_end - end <= cfg.fused_learning_steps:
            ratios.append(prev.fused_ratio)
        assert d.fused_scale == pytest.approx(max(1.0, np.mean(ratios)))
        # the empirical null once three windows are learned
        assert d.fused_null == ("empirical" if len(ratios) >= MIN_WINDOWS else "chi2")
    assert validated[-1].step_end - end > cfg.fused_learning_steps
    assert validated[-1].fused_scale == validated[-2].fused_scale
    # target Z: each window's own S
    assert fm.fused.own_s
    # the factor and the learned null are part of the saved calibration
    again = FleetMonitor("default", cfg, fleet.descriptors())
    assert again.restore_state(fm.export_state())
    assert again.fused.scale == fm.fused.scale
    assert again.fused.learned == fm.fused.learned
    learned = fm.fused.learned
    assert learned.count == len(ratios) and learned.total == pytest.approx(sum(ratios))
    assert learned.log_sum == pytest.approx(np.log(ratios).sum())


@pytest.mark.slow
def test_target_f_takes_its_p_value_from_the_learned_null(capsys):
    """With target F (as with Z) the fused global test's p-value is the predictive t tail of the
    validation and learning windows' log t / dof (core.null), reported as the chi2(dof)
    value with that p-value; "chi2" keeps the scaled chi2 form on the same windows."""
    kw = dict(
        window=1200,
        calibration_steps=800,
        warmup=300,
        target="F",
        bank_target="output",
        fused_validation_steps=600,
        fused_learning_steps=900,
    )
    cfg = MonitorConfig(**kw)
    _, mon, diags = _eight(cfg, 2300)
    fm = mon.fleets["default"]
    end = fm.ref_steps[1]
    learned = LearnedNull()
    empirical = 0
    for d in diags:
        assert d.global_ is not None and d.fused_ratio is not None
        if d.fused_scale is not None and learned.ready:
            assert d.fused_null == "empirical"
            p = np.exp(learned.log_sf(d.fused_ratio, cfg.fused_null_dof))
            assert d.global_.p_value == pytest.approx(p, rel=1e-6)
            assert d.global_.statistic == pytest.approx(stats.chi2.isf(p, d.global_.dof), rel=1e-6)
            empirical += 1
        else:
            assert d.fused_null == "chi2"
        if not d.alarm and d.step_end - end <= cfg.fused_learning_steps:
            learned = learned.add(d.fused_ratio)
    assert empirical >= 2 and fm.fused.learned == learned
    print_diagnosis(diags[-1])
    line = next(x for x in capsys.readouterr().out.splitlines() if "fused global" in x)
    assert f"empirical null (t/dof {diags[-1].fused_ratio:.2f})" in line
    # the same windows under the scaled chi2 null
    last = fm.windows.blocks[-1]
    fm.cfg = MonitorConfig(**kw, fused_null="chi2")
    d = fm.diagnose(last)
    assert d.fused_null == "chi2" and d.global_ is not None
    assert d.global_.statistic == pytest.approx(d.fused_ratio * d.global_.dof / fm.fused.scale)


@pytest.mark.parametrize(("field", "value"), [("fused_null", "bootstrap"), ("fused_null_dof", 0.5)])
def test_fused_null_options_are_checked(field, value):
    with pytest.raises(ValueError, match=field):
        MonitorConfig(**{field: value})


@pytest.mark.slow
def test_fused_tests_leave_out_the_rules_a_window_barely_visits(capsys):
    cfg = MonitorConfig(window=1200, calibration_steps=800, warmup=300, fused_validation_steps=0)
    _, mon, diags = _eight(cfg, 1700)
    fm = mon.fleets["default"]
    assert diags and fm.fused.model is not None and fm.windows.blocks
    d = fm.diagnose(fm.windows.blocks[-1])
    assert d.global_ is not None and d.fused_rules == [0, 1, 2, 3] and d.global_.dof == 92
    # the same window as if its traffic reached cell 2 at a hundredth of its rate: rule 2's
    # samples (and so its rows of J and H) scaled by 0.1
    win = fm.windows.blocks[-1]
    scale = np.ones(fm.fused.model.p)
    scale[fm.fused.model.consequent_columns(2)] = 0.1
    assert win.fused_sum is not None and win.fused_gram is not None
    assert win.fused_outer is not None
    starved = dataclasses.replace(
        win,
        fused_sum=scale * win.fused_sum,
        fused_gram=scale[:, None] * win.fused_gram * scale,
        fused_outer=scale[:, None] * win.fused_outer * scale,
    )
    d = fm.diagnose(starved)
    assert d.fused_rules == [0, 1, 3]
    assert d.global_ is not None and d.global_.dof == 92 - fm.fused.model.rule_columns(2).size
    assert [r.filter_id for r in d.sensitivity] == [r.filter_id for r in d.minmax] == [0, 1, 3]
    assert "2" in d.status  # still reported on by the bank and the other tests
    print_diagnosis(d)
    line = next(x for x in capsys.readouterr().out.splitlines() if "fused global" in x)
    assert "(dof 69," in line and line.endswith("; rules 0, 1, 3)")
    fm.cfg = dataclasses.replace(cfg, fused_min_rule_share=0.0)
    assert fm.diagnose(starved).fused_rules == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="fused_min_rule_share"):
        MonitorConfig(fused_min_rule_share=1.0)
