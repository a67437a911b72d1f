"""A changed descriptor of a calibrated filter is an event, not an order: held (and said)
while the fleet stays monitored, applied when its source puts it again later or a
recalibration is asked for, withdrawn by the calibrated one (the seeded ship fleet through
the service's monitor, in-process)."""

from __future__ import annotations

from fdi_service.monitor import Monitor, MonitorConfig
from fdi_service.schema import FilterDescriptor
from vessel_sim.fleet import Fleet, FleetConfig

CONFIRM = 100


def _calibrated() -> tuple[Fleet, Monitor]:
    fleet = Fleet(FleetConfig(ships=6, seed=3))
    m = Monitor(
        MonitorConfig(
            warmup=20,
            calibration_steps=300,
            window=1000,
            fused_test=False,
            descriptor_confirm_steps=CONFIRM,
        )
    )
    for d in fleet.descriptors():
        m.add_descriptor(d)
    for _ in range(450):
        for b in fleet.step().estimates:
            m.ingest(b)
    assert m.fleets["default"].phase == "monitoring"
    return fleet, m


def _run(fleet: Fleet, m: Monitor, steps: int) -> None:
    for _ in range(steps):
        for b in fleet.step().estimates:
            m.ingest(b)


def _changed(d: FilterDescriptor) -> FilterDescriptor:
    p = dict(d.parameters)
    p["d11"] *= 1.0001  # 0.01 %: what a peer's stray put looked like
    return d.model_copy(update={"parameters": p})


def test_a_stray_changed_descriptor_is_held_and_the_fleet_stays_monitored() -> None:
    fleet, m = _calibrated()
    fm = m.fleets["default"]
    calibrated = fleet.descriptors()[2]
    m.add_descriptor(_changed(calibrated))
    assert fm.phase == "monitoring" and list(fm.pending) == [2]
    assert "parameters.d11" in fm.pending[2][2] and fm.descriptor_changes == 1
    assert fm.descriptors[2] == calibrated  # still monitored on the calibrated descriptor
    (notice,) = fm.take_notices()  # an event on fdi/{fleet}/alarms/notice
    assert notice.kind == "descriptor_changed" and notice.filter_id == 2
    assert "parameters.d11" in notice.summary
    _run(fleet, m, 50)
    m.add_descriptor(_changed(calibrated))  # again, but sooner than CONFIRM steps: held
    assert fm.phase == "monitoring" and list(fm.pending) == [2]
    assert fm.take_notices() == []  # the same change is said once
    m.add_descriptor(calibrated)  # the calibrated one again: the change is withdrawn
    assert fm.pending == {} and fm.phase == "monitoring"


def test_a_changed_descriptor_confirmed_by_its_source_recalibrates() -> None:
    fleet, m = _calibrated()
    fm = m.fleets["default"]
    new = _changed(fleet.descriptors()[2])
    m.add_descriptor(new)
    _run(fleet, m, CONFIRM)
    m.add_descriptor(new)  # the source puts it again, CONFIRM steps later
    assert fm.pending == {} and fm.phase == "calibrating" and fm.descriptors[2] == new
    kinds = [n.kind for n in fm.take_notices()]
    assert kinds == ["descriptor_changed", "descriptor_confirmed"]


def test_a_recalibration_asked_for_applies_the_held_descriptor() -> None:
    fleet, m = _calibrated()
    fm = m.fleets["default"]
    new = _changed(fleet.descriptors()[1])
    m.add_descriptor(new)
    fm.recalibrate()
    assert fm.pending == {} and fm.descriptors[1] == new and fm.phase == "calibrating"
