"""The read model of the service: what the HTTP API and the event stream read of a fleet,
taken from its monitor under the runtime's lock (:class:`~fdi_service.runtime.ServiceRuntime`
calls these; the API never sees the monitor itself)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from .monitor import MonitorConfig, Phase
from .monitor.sources import source_name
from .schema import (
    CalibrationInfo,
    Diagnosis,
    FilterStatus,
    FleetInfo,
    OtherSourceInfo,
)

if TYPE_CHECKING:
    from .monitor import FleetMonitor

__all__ = ["FleetView", "fleet_problems", "fleet_view", "window_event"]


@dataclass(frozen=True)
class FleetView:
    """What the API reads of one fleet: a snapshot taken under the monitor's lock."""

    info: FleetInfo
    phase: Phase
    samples_seen: int
    latest: Diagnosis | None
    calibration: CalibrationInfo | None
    config: MonitorConfig
    status: dict[int, FilterStatus]


def fleet_problems(name: str, fm: FleetMonitor) -> list[str]:
    """What makes fleet ``name``'s part of the health degraded: changed descriptors held, a
    second source, batches sliced for no shard, a failed calibration, filters no test
    covers (one line each)."""
    out: list[str] = []
    out.extend(
        f"fleet {name} filter {l}: a changed descriptor ({what}, step {step}) "
        "waits for its source to confirm it; monitored on the calibrated one"
        for l, (_, step, what) in sorted(fm.pending.items())
    )
    out.extend(
        f"fleet {name}: a second source ({source_name(o.source)}) publishes "
        f"filters {sorted(o.batches)}: {o.total} batches dropped (other_source), "
        f"the first source kept"
        for o in fm.sources.active(fm.n_filters)
    )
    if fm.aggregator is not None:
        out.extend(f"fleet {name} {p}" for p in fm.aggregator.slices.problems())
    if fm.phase == "calibration_failed":
        out.append(f"fleet {name}: calibration failed: {fm.calibration_error}")
    elif fm.unmonitored:
        out.extend(
            f"fleet {name} filter {l}: unmonitored: {why}"
            for l, why in sorted(fm.unmonitored.items())
        )
    return out


def fleet_view(fm: FleetMonitor) -> FleetView:
    """The fleet's :class:`FleetView` (called under the runtime's lock)."""
    return FleetView(
        info=FleetInfo(
            fleet=fm.fleet,
            n_filters=fm.n_filters,
            grid=next(iter(fm.descriptors.values())).grid,
            cell_spread=fm.spread,
            state=fm.phase,
            unmonitored={str(l): r for l, r in sorted(fm.unmonitored.items())},
            calibration_error=fm.calibration_error,
            calibration_failures=fm.calibration_failures,
            pending_descriptors={
                str(l): f"{what} (at step {step})"
                for l, (_, step, what) in sorted(fm.pending.items())
            },
            descriptor_changes=fm.descriptor_changes,
            sources={str(l): source_name(s) for l, s in sorted(fm.sources.current.items())},
            other_sources=[
                OtherSourceInfo(
                    source=source_name(o.source),
                    filters=sorted(o.batches),
                    batches=o.total,
                    last_step=o.last_step,
                    active=fm.sources.is_active(o, fm.n_filters),
                )
                for o in fm.sources.newest_first()
            ],
            source_takeovers=fm.sources.switches,
            samples_seen=fm.samples_seen,
            windows=fm.windows_done,
            restarts=fm.restarts,
            partial_batches=fm.aligner.partial,
            slices_mismatch={str(l): n for l, n in sorted(fm.slices_mismatch.items())},
            last_step=fm.last_processed,
        ),
        phase=fm.phase,
        samples_seen=fm.samples_seen,
        latest=fm.latest,
        calibration=fm.calibration,
        config=fm.cfg,
        status=dict(fm.status),
    )


def window_event(d: Diagnosis) -> dict[str, Any]:
    """The compact form of a window's report on the event stream (the dashboard's feed)."""
    return {
        "fleet": d.fleet,
        "window_index": d.window_index,
        "window_end": d.window_end,
        "alarm": d.alarm,
        "isolated": d.isolated,
        "raised_by": d.raised_by,
        "status": d.status,
        "summary": d.summary,
        "bank": [
            {"filter_id": r.filter_id, "statistic": r.statistic, "threshold": r.threshold}
            for r in d.bank
        ],
    }
