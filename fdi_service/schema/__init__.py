"""The wire contract of fleet-fdi: what simulator, service and clients say to each other.

Every message carries ``schema_version``; a reader rejects a version it does not know.
Estimate batches (the hot path, one per local filter per step) travel in a compact binary
encoding (:func:`encode_estimates` / :func:`decode_estimates`); everything else is JSON from
the pydantic models of its modules: :mod:`.base` (versions, names, key
space), :mod:`.messages` (descriptors, truth, faults), :mod:`.estimates` (batches and their
codec), :mod:`.reports` (results, diagnosis, health), :mod:`.api` (HTTP bodies).

This package is imported by ``vessel_sim`` and ``clients``; it imports nothing of theirs.

Zenoh key space (versions 1 to 4, see docs/api.md):

- ``fleet/{fleet}/filters/{filter}/descriptor``  -- :class:`FilterDescriptor` (JSON; queryable)
- ``fleet/{fleet}/filters/{filter}/estimates``   -- estimate batch (binary)
- ``fleet/{fleet}/filters/{filter}/estimates/{S}/{s}`` -- slice s of S of a batch (binary,
  version 4: the ships whose :func:`ship_slice` is s; a shard K/S takes slice K only)
- ``fleet/{fleet}/ships/{ship}/truth``            -- :class:`ShipTruth` (JSON, evaluation only)
- ``fleet/{fleet}/control/faults``               -- :class:`FaultCommand` (JSON; queryable
  replying :class:`FaultAck`)
- ``fdi/{fleet}/alarms/{filter}``                -- :class:`AlarmEvent` (JSON)
- ``fdi/{fleet}/alarms/notice``                  -- :class:`FleetNotice` (JSON, version 3)
- ``fdi/services/{instance}``                    -- liveliness token of a running service
- ``fdi/services/{instance}/ingest``             -- queryable: its ingest queue's depth and
  capacity (JSON), on which a publisher paces itself
"""

from __future__ import annotations

from .api import (
    CalibrateAccepted,
    CalibrateRequest,
    ConfigView,
    DeploymentInfo,
    FilterHistory,
    FilterWindow,
    FleetInfo,
    Health,
    IngestInfo,
    OtherSourceInfo,
    ShipTrack,
    StoreInfo,
    Tracks,
    Transition,
)
from .base import (
    ACCEPTED_VERSIONS,
    KIND_SPECS,
    MAX_SLICES,
    OUTPUT_NAMES,
    PHYSICAL_PARAMETERS,
    SCHEMA_VERSION,
    FilterStatus,
    KindSpec,
    ParameterName,
    alarm_id,
    alarms_key,
    check_fleet_name,
    check_slice_count,
    descriptor_key,
    estimates_key,
    faults_key,
    health_key,
    ingest_key,
    liveliness_key,
    new_source_id,
    parse_change,
    parse_estimates_key,
    ship_slice,
    truth_key,
)
from .estimates import (
    MAX_SHIPS_PER_BATCH,
    DecodeError,
    EstimateArrays,
    EstimateBatch,
    ShipEstimate,
    decode_estimates,
    encode_estimates,
    merge_slices,
    split_slices,
)
from .messages import (
    FAULT_KINDS,
    SENSOR_FAULT_KINDS,
    FaultAck,
    FaultCommand,
    FaultKind,
    FilterDescriptor,
    Geodetic,
    Grid,
    LinearSpec,
    ModelKindName,
    ShipTruth,
    parse_fault_spec,
)
from .reports import (
    AlarmEvent,
    ArmaxCheck,
    CalibrationInfo,
    ConsistencyReport,
    Diagnosis,
    FilterHealth,
    FilterTestResult,
    FleetNotice,
    NoticeKind,
    PhysicalTestResult,
    SensorTestResult,
    StatusChange,
    TestResult,
    TuningTestResult,
)

__all__ = [
    "AlarmEvent",
    "ArmaxCheck",
    "CalibrateAccepted",
    "CalibrateRequest",
    "CalibrationInfo",
    "ConfigView",
    "ConsistencyReport",
    "DecodeError",
    "Diagnosis",
    "EstimateArrays",
    "EstimateBatch",
    "FaultAck",
    "FAULT_KINDS",
    "SENSOR_FAULT_KINDS",
    "FaultCommand",
    "FaultKind",
    "FilterDescriptor",
    "FilterHealth",
    "FilterHistory",
    "FilterStatus",
    "FilterTestResult",
    "FilterWindow",
    "FleetInfo",
    "FleetNotice",
    "NoticeKind",
    "Grid",
    "DeploymentInfo",
    "Health",
    "IngestInfo",
    "OtherSourceInfo",
    "StoreInfo",
    "MAX_SHIPS_PER_BATCH",
    "PHYSICAL_PARAMETERS",
    "ParameterName",
    "PhysicalTestResult",
    "TuningTestResult",
    "SCHEMA_VERSION",
    "ACCEPTED_VERSIONS",
    "KIND_SPECS",
    "OUTPUT_NAMES",
    "KindSpec",
    "Geodetic",
    "LinearSpec",
    "ModelKindName",
    "ShipEstimate",
    "ShipTrack",
    "ShipTruth",
    "SensorTestResult",
    "StatusChange",
    "TestResult",
    "Tracks",
    "Transition",
    "alarm_id",
    "alarms_key",
    "new_source_id",
    "check_fleet_name",
    "check_slice_count",
    "decode_estimates",
    "descriptor_key",
    "encode_estimates",
    "estimates_key",
    "parse_estimates_key",
    "ship_slice",
    "MAX_SLICES",
    "split_slices",
    "merge_slices",
    "faults_key",
    "health_key",
    "liveliness_key",
    "ingest_key",
    "parse_change",
    "parse_fault_spec",
    "truth_key",
]
