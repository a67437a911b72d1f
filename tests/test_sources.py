"""A second publisher on a fleet's filters is told apart by the source id of its batches:
dropped (other_source), said once, and never mixed into a calibration; a publisher that
restarted (a new source, the old one silent) takes its filters over (the seeded ship fleet
through the service's monitor, in-process; the processes' test is in test_operations)."""

from __future__ import annotations

import dataclasses

import pytest

from fdi_service.monitor import Monitor, MonitorConfig, Rejected
from fdi_service.monitor.sources import MAX_OTHERS, SourceGate
from fdi_service.schema import EstimateArrays
from vessel_sim.fleet import Fleet, FleetConfig

A, B = 0x1111, 0x2222
TAKEOVER = 20


def _monitor(fleet: Fleet) -> Monitor:
    m = Monitor(
        MonitorConfig(
            warmup=20,
            calibration_steps=300,
            window=1000,
            fused_test=False,
            source_takeover_steps=TAKEOVER,
        )
    )
    for d in fleet.descriptors():
        m.add_descriptor(d)
    return m


def _batches(fleet: Fleet, source: int) -> list[EstimateArrays]:
    return [dataclasses.replace(b, source=source) for b in fleet.step().estimates]


def _feed(m: Monitor, batches: list[EstimateArrays]) -> list[str]:
    """Ingest; the reasons of the rejected batches."""
    out = []
    for b in batches:
        try:
            m.ingest(b)
        except Rejected as r:
            out.append(r.reason)
    return out


def test_a_second_live_source_is_dropped_said_once_and_kept_out_of_the_calibration() -> None:
    first = Fleet(FleetConfig(ships=6, seed=3))
    second = Fleet(FleetConfig(ships=4, seed=8, cell_size=800.0))  # another run, other grid
    m = _monitor(first)
    fm = m.fleets["default"]
    for _ in range(30):
        assert _feed(m, _batches(first, A)) == []
    for _ in range(60):
        second.step()  # the second source's step counter is ahead of the first's
    reasons: list[str] = []
    for _ in range(420):  # both publish, step by step, for longer than TAKEOVER steps
        reasons += _feed(m, _batches(second, B))
        assert _feed(m, _batches(first, A)) == []
    assert set(reasons) == {"other_source"} and len(reasons) == 420 * 4
    assert fm.restarts == 0 and fm.sources.switches == 0
    assert fm.sources.current == dict.fromkeys(range(4), A)
    (other,) = fm.sources.active(fm.n_filters)
    assert other.source == B and other.batches == dict.fromkeys(range(4), 420)
    kinds = [n.kind for n in fm.take_notices()]
    assert kinds == ["second_source"]  # said once, not per batch
    # calibrated on the first source's steps alone, its own counter
    assert fm.phase == "monitoring"
    first_step, last_step = fm.ref_steps
    assert 20 <= first_step and last_step < 450


def test_a_restarted_source_takes_over_and_the_reference_period_starts_again() -> None:
    old = Fleet(FleetConfig(ships=6, seed=3))
    m = _monitor(old)
    fm = m.fleets["default"]
    for _ in range(120):  # into the reference period, then the publisher dies
        _feed(m, _batches(old, A))
    assert fm.phase == "calibrating"
    new = Fleet(FleetConfig(ships=6, seed=3))  # it comes back: new source, steps from 0
    dropped = []
    for _ in range(TAKEOVER - 1):
        dropped += _feed(m, _batches(new, B))
    assert set(dropped) == {"other_source"} and fm.sources.switches == 0
    for _ in range(500):
        _feed(m, _batches(new, B))
    assert fm.sources.current == dict.fromkeys(range(4), B) and fm.sources.switches == 4
    notices = fm.take_notices()
    assert [n.kind for n in notices].count("source_takeover") == 4
    assert all(n.source == f"{B:016x}" for n in notices if n.kind == "source_takeover")
    assert fm.phase == "monitoring"
    # the reference lies on the new source's steps after its takeover, none of the old's
    assert fm.ref_steps[0] >= TAKEOVER
    assert fm.sources.active(fm.n_filters) == []  # the old one is silent: nothing to say


@pytest.mark.parametrize("alone", [TAKEOVER - 1, TAKEOVER])
def test_the_takeover_needs_its_steps_without_the_first_source(alone: int) -> None:
    g = SourceGate("f", TAKEOVER)
    assert g.offer(0, A, 0) == "take"
    verdicts = []
    for k in range(alone):
        verdicts.append(g.offer(0, B, 100 + k))
        verdicts.append(g.offer(0, B, 100 + k))  # a step counts once
    if alone < TAKEOVER:
        assert set(verdicts) == {"drop"}
        assert g.offer(0, A, 1) == "take"  # the first source again: the count starts over
        assert all(g.offer(0, B, 200 + k) == "drop" for k in range(TAKEOVER - 1))
    else:
        assert verdicts[-2:] == ["switch", "take"] and set(verdicts[:-2]) == {"drop"}
        assert g.current[0] == B
        assert g.offer(0, A, 2) == "drop"  # the old source is now the second one


def test_unnamed_sources_are_one_source() -> None:
    """Version-1 and -2 batches carry no id (0): they cannot be told apart, as before."""
    g = SourceGate("f", TAKEOVER)
    assert {g.offer(l, 0, k) for k in range(50) for l in range(3)} == {"take"}
    assert g.offer(1, A, 50) == "drop" and g.others[A].batches == {1: 1}


def test_invented_source_ids_are_bounded() -> None:
    g = SourceGate("f", TAKEOVER)
    g.offer(0, A, 0)
    for k in range(1000):
        assert g.offer(0, 10_000 + k, k) == "drop"
    assert len(g.others) == MAX_OTHERS and len(g._alone[0]) == MAX_OTHERS
    assert min(g.others) == 10_000 + 1000 - MAX_OTHERS  # the most recent are kept
