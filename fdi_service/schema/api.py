"""Bodies of the HTTP API that are not messages of their own."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from .base import FilterStatus
from .messages import Grid

__all__ = [
    "IngestInfo",
    "Health",
    "FleetInfo",
    "OtherSourceInfo",
    "FilterWindow",
    "FilterHistory",
    "ShipTrack",
    "Tracks",
    "CalibrateRequest",
    "CalibrateAccepted",
    "ConfigView",
    "Transition",
]


# ---------------------------------------------------------------- REST API bodies
class IngestInfo(BaseModel):
    received: int
    estimate_bytes: int = Field(
        0,
        description="Payload bytes of the estimate batches received since start [B] (a shard "
        "receives its slice's share of sliced batches, all of whole ones)",
    )
    processed: int
    dropped: dict[str, int] = Field(description="Dropped messages by reason")
    dropped_total: int
    queue_depth: int
    queue_capacity: int
    queue_bytes: int = Field(0, description="Payload bytes waiting in the ingest queue [B]")
    queue_bytes_capacity: int = Field(0, description="Byte bound of the ingest queue [B]")
    samples_per_s: float = Field(description="(filter, ship) samples ingested, last 10 s [1/s]")
    samples_total: int = Field(0, description="(filter, ship) samples ingested since start")


class StoreInfo(BaseModel):
    error: str | None = Field(
        None, description="The last write error while writes wait in memory (None: none wait)"
    )
    queued: int = Field(0, description="Writes waiting in memory for the file")
    queued_bytes: int = Field(0, description="Their size [B]")
    lost: int = Field(0, description="Queued reports dropped beyond the bound since start")
    errors: int = Field(0, description="Failed writes since start, retries included")
    unstored: dict[str, list[int]] = Field(
        default_factory=dict, description="Per fleet, the windows only in memory"
    )


class DeploymentInfo(BaseModel):
    """This process's part in a sharded deployment (the Deployment page)."""

    role: Literal["shard", "aggregator"]
    shard: str | None = Field(None, description="A shard's K/N")
    active: bool | None = Field(
        None, description="An aggregator's: whether it is the active one (else a standby)"
    )
    aggregators: list[str] = Field(
        default_factory=list, description="The aggregators alive, oldest (the active) first"
    )
    shards: int | None = Field(None, description="The shards an aggregator joins")
    shards_alive: list[int] = Field(default_factory=list, description="Those with a token")
    partials_in: int = Field(0, description="Partials an aggregator received")
    partials_out: int = Field(0, description="Partials a shard put")
    takeovers: int = Field(0, description="Times this aggregator became the active one")
    left_to_shards: int = Field(
        0, description="Batches an aggregator left undecoded to its shards (calibrated fleets)"
    )
    receives_estimates: bool = Field(
        True,
        description="An aggregator's: whether it subscribes to the estimate batches (only "
        "while some fleet has no calibration: then the shards alone receive them)",
    )


class Health(BaseModel):
    status: Literal["ok", "degraded"] = Field(
        "ok",
        description="degraded: the store refuses writes, or some fleet has filters no test "
        "covers (see problems)",
    )
    problems: list[str] = Field(
        default_factory=list, description="Why the status is degraded, one line each"
    )
    version: str
    instance: str = Field(description="This instance's id (its Zenoh liveliness token)")
    uptime_s: float = Field(description="Seconds since the service started [s]")
    ingest: IngestInfo
    store: StoreInfo = Field(default_factory=StoreInfo)
    fleets: list[str]
    deployment: DeploymentInfo | None = Field(
        None, description="A shard's or aggregator's part (None: one process)"
    )


class OtherSourceInfo(BaseModel):
    """A second publisher of a fleet's filters (FleetInfo.other_sources)."""

    source: str = Field(description="Its id (16 hex digits)")
    filters: list[int] = Field(description="The filters whose batches it sends")
    batches: int = Field(description="Its batches dropped (other_source)")
    last_step: int = Field(description="Its last step, on its own counter [steps]")
    active: bool = Field(
        description="Whether it publishes now (within the last source_takeover_steps steps)"
    )


class FleetInfo(BaseModel):
    fleet: str
    n_filters: int
    grid: Grid
    cell_spread: float = Field(description="Membership spread v [m]")
    state: str = Field(description="calibrating | monitoring | calibration_failed")
    unmonitored: dict[str, str] = Field(
        default_factory=dict, description="Filters no test covers, with the reason"
    )
    calibration_error: str | None = Field(None, description="Why the last calibration failed")
    calibration_failures: int = 0
    pending_descriptors: dict[str, str] = Field(
        default_factory=dict,
        description="Changed descriptors of calibrated filters held until their source "
        "confirms them, per filter: what changed and when",
    )
    descriptor_changes: int = Field(0, description="Changed descriptors seen since start")
    sources: dict[str, str] = Field(
        default_factory=dict,
        description="Each filter's source: the publisher id its batches carry (16 hex digits; "
        "'unnamed' for version-1/2 batches)",
    )
    other_sources: list[OtherSourceInfo] = Field(
        default_factory=list,
        description="Second publishers of the fleet's filters seen since start (the 16 most "
        "recent), newest first: their batches are dropped as other_source",
    )
    source_takeovers: int = Field(
        0, description="Times a new source took a filter over from a silent one"
    )
    samples_seen: int
    windows: int
    restarts: int = Field(description="Times the source's step count restarted")
    partial_batches: int = Field(
        0,
        description="Filters' steps processed with some of their slices missing (sliced "
        "batches, schema version 4: the missing ships untracked that step)",
    )
    slices_mismatch: dict[str, int] = Field(
        default_factory=dict,
        description="An aggregator's: per filter, the slice count of batches its shards do "
        "not subscribe to (publish with --slices N, N the shards)",
    )
    last_step: int = Field(description="Newest step processed (-1: none since start) [steps]")


class FilterWindow(BaseModel):
    """One filter's statistics in one window (an item of its history)."""

    window_index: int
    window_start: float = Field(description="[s]")
    window_end: float = Field(description="[s]")
    status: FilterStatus
    bank: dict[str, Any] | None
    bank_global: dict[str, Any] | None
    sensitivity: dict[str, Any] | None
    minmax: dict[str, Any] | None
    physical: list[dict[str, Any]]
    tuning: dict[str, Any] | None = None
    sensor: dict[str, Any] | None = None
    consistency: dict[str, Any] | None


class FilterHistory(BaseModel):
    fleet: str
    filter_id: int
    items: list[FilterWindow] = Field(description="Newest first")
    next_before: int | None = Field(
        description="Pass as ?before= for the next (older) page; null on the last page"
    )


class ShipTrack(BaseModel):
    ship_id: int
    points: list[tuple[float, float, float, float]] = Field(
        description="Fused estimate: time [s], x [m], y [m], heading [rad], oldest first"
    )
    lat_lon: list[tuple[float, float]] | None = Field(
        None,
        description="The points' latitude and longitude [deg] (grids with a geodetic reference)",
    )


class Tracks(BaseModel):
    fleet: str
    every_steps: int = Field(description="Steps between kept points [steps]")
    ships: list[ShipTrack]
    cells: list[list[tuple[float, float]]] | None = Field(
        None,
        description="Each cell's corners (south-west, south-east, north-east, north-west) as "
        "latitude, longitude [deg], by filter id (grids with a geodetic reference)",
    )


class CalibrateRequest(BaseModel):
    """Recalibrate on a reference period that starts at or after the next step."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"start_step": 5000, "steps": 1500}, {}]},
    )

    start_step: int | None = Field(
        None,
        ge=0,
        le=2**62,
        description="First step of the period (default: the next step) [steps]",
    )
    steps: int | None = Field(
        None, ge=50, le=10**9, description="Its length (default: as configured)"
    )


class CalibrateAccepted(BaseModel):
    fleet: str
    state: str
    start_step: int = Field(description="[steps]")
    steps: int = Field(description="[steps]")


class ConfigView(BaseModel):
    fleet: str
    config: dict[str, Any] = Field(description="All method options in force")
    lag_policy: Literal["data", "fixed"]
    recalibrating: bool = Field(False, description="Whether this change started one")


class Transition(BaseModel):
    """A stored status transition (REST ``.../alarms``)."""

    filter_id: int
    window_index: int | None
    window_end: float | None = Field(description="[s]")
    previous: FilterStatus
    status: FilterStatus
    raised_by: list[str]
    summary: str
    created_at: str = Field(description="Wall-clock time it was stored (ISO 8601, UTC)")
