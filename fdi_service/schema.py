"""The wire contract of fleet-fdi: what simulator, service and clients say to each other.

Every message carries ``schema_version``; a reader rejects a version it does not know.
Estimate batches (the hot path, one per local filter per step) travel in a compact binary
encoding (:func:`encode_estimates` / :func:`decode_estimates`); everything else is JSON from
the pydantic models below.

This module is imported by ``vessel_sim`` and ``clients``; it imports nothing of theirs.

Zenoh key space (version 1, see docs/api.md):

- ``fleet/{fleet}/filters/{filter}/descriptor``  -- :class:`FilterDescriptor` (JSON; queryable)
- ``fleet/{fleet}/filters/{filter}/estimates``   -- estimate batch (binary)
- ``fleet/{fleet}/ships/{ship}/truth``            -- :class:`ShipTruth` (JSON, evaluation only)
- ``fleet/{fleet}/control/faults``               -- :class:`FaultCommand` (JSON; queryable
  replying :class:`FaultAck`)
- ``fdi/{fleet}/alarms/{filter}``                -- :class:`AlarmEvent` (JSON)
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, field_validator

SCHEMA_VERSION = 1

PHYSICAL_PARAMETERS: tuple[str, ...] = (
    "m11",
    "m22",
    "m23",
    "m33",
    "d11",
    "d22",
    "d23",
    "d32",
    "d33",
)
ParameterName = Literal["m11", "m22", "m23", "m33", "d11", "d22", "d23", "d32", "d33"]
FilterStatus = Literal["calibrating", "healthy", "faulty"]

_NAME_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def parse_change(text: str) -> float:
    """'0.5%' -> 0.005, '-1%' -> -0.01, '0.002' -> 0.002."""
    t = text.strip()
    value = float(t[:-1]) / 100.0 if t.endswith("%") else float(t)
    if not math.isfinite(value) or abs(value) >= 0.5:
        raise ValueError(f"change {text!r} must be a finite relative change below 50 %")
    return value


def check_fleet_name(name: str) -> str:
    """Return ``name`` if it is a valid fleet id (letters, digits, ``_``, ``-``; 1-64 chars)."""
    if not _NAME_RE.match(name):
        raise ValueError(f"fleet name {name!r} must match {_NAME_RE.pattern}")
    return name


# ---------------------------------------------------------------- key space
def descriptor_key(fleet: str, filter_id: int | str) -> str:
    return f"fleet/{fleet}/filters/{filter_id}/descriptor"


def estimates_key(fleet: str, filter_id: int | str) -> str:
    return f"fleet/{fleet}/filters/{filter_id}/estimates"


def truth_key(fleet: str, ship: int | str) -> str:
    return f"fleet/{fleet}/ships/{ship}/truth"


def faults_key(fleet: str) -> str:
    return f"fleet/{fleet}/control/faults"


def alarms_key(fleet: str, filter_id: int | str) -> str:
    return f"fdi/{fleet}/alarms/{filter_id}"


def health_key(fleet: str, filter_id: int | str) -> str:
    return f"fdi/{fleet}/health/{filter_id}"


def liveliness_key(instance: str) -> str:
    """Liveliness token of one running service instance."""
    return f"fdi/services/{instance}"


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    schema_version: int = SCHEMA_VERSION

    @field_validator("schema_version")
    @classmethod
    def _known_version(cls, v: int) -> int:
        if v != SCHEMA_VERSION:
            raise ValueError(f"unsupported schema_version {v} (this reader knows {SCHEMA_VERSION})")
        return v


# ---------------------------------------------------------------- descriptors
class Grid(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    rows: int = Field(ge=1, le=64)
    cols: int = Field(ge=1, le=64)
    cell_size: float = Field(gt=0, description="Side of a square cell [m]")
    origin: tuple[float, float] = Field(description="South-west corner of the area [m]")


class FilterDescriptor(_Message):
    """What a fusion centre knows of one local filter (JSON)."""

    fleet: str
    filter_id: int = Field(ge=0)
    n_filters: int = Field(ge=1, description="Number of local filters in the fleet's grid")
    grid: Grid
    cell_centre: tuple[float, float] = Field(description="Centre of the filter's cell [m]")
    cell_spread: float = Field(gt=0, description="Spread v of the Gaussian membership [m]")
    coverage: tuple[float, float, float, float] = Field(
        description="Area the filter tracks ships in: x_min, x_max, y_min, y_max [m]"
    )
    model_kind: Literal["ship3dof", "usv"] = Field(
        "ship3dof",
        description="ship3dof: the 3-DOF ship of Eqs. 10.12-10.17 (input: earth-frame force "
        "[N, N, N m]); usv: the underactuated vessel of Eq. 10.119 (input [tau_u, 0, tau_r] "
        "[m/s^2, -, rad/s^2]; parameters M = I, D = diag(0, beta, 0))",
    )
    filter_kind: str = "sdkf-ekf"
    parameters: dict[str, float] = Field(description="Nominal model parameters (SI units)")
    ts: float = Field(gt=0, description="Sampling period Ts [s]")
    process_noise: list[list[float]] = Field(description="Q, 6x6 (SI units)")
    measurement_noise: list[list[float]] = Field(description="R, 3x3 [m^2, rad^2]")

    @field_validator("fleet")
    @classmethod
    def _fleet(cls, v: str) -> str:
        return check_fleet_name(v)

    @field_validator("parameters")
    @classmethod
    def _params(cls, v: dict[str, float]) -> dict[str, float]:
        missing = [p for p in PHYSICAL_PARAMETERS if p not in v]
        if missing:
            raise ValueError(f"parameters lack {missing}")
        return v


# ---------------------------------------------------------------- estimates
class ShipEstimate(BaseModel):
    """One ship's entry in an estimate batch (JSON form; the wire uses the binary form)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    ship_id: int = Field(ge=0, lt=2**62)
    track_age: int = Field(ge=0, description="Steps since the filter started this track")
    y_pred: tuple[float, float, float] = Field(description="C x(k|k-1): x [m], y [m], psi [rad]")
    innovation: tuple[float, float, float] = Field(description="z(k) - y_pred [m, m, rad]")
    innovation_cov: list[list[float]] = Field(description="S(k), 3x3 [m^2, rad^2]")
    u: tuple[float, float, float] = Field(description="Earth-frame input tau* [N, N, N m]")
    z: tuple[float, float, float] = Field(description="Measurement [m, m, rad]")


class EstimateBatch(_Message):
    """One local filter's output for one step, batched over the ships it tracks."""

    fleet: str
    filter_id: int = Field(ge=0, lt=2**31)
    step: int = Field(ge=0)
    time: float = Field(description="Simulated time of the step [s]")
    ships: list[ShipEstimate]

    @field_validator("fleet")
    @classmethod
    def _fleet(cls, v: str) -> str:
        return check_fleet_name(v)


@dataclass(frozen=True, slots=True)
class EstimateArrays:
    """The array form of an :class:`EstimateBatch` (what the monitor works on).

    Shapes: ``n`` ships; ``ship_ids (n,)``, ``track_age (n,)``, ``y_pred, innovation, u, z (n, 3)``,
    ``innovation_cov (n, 3, 3)``.
    """

    fleet: str
    filter_id: int
    step: int
    time: float
    ship_ids: npt.NDArray[np.int64]
    track_age: npt.NDArray[np.int64]
    y_pred: npt.NDArray[np.float64]
    innovation: npt.NDArray[np.float64]
    innovation_cov: npt.NDArray[np.float64]
    u: npt.NDArray[np.float64]
    z: npt.NDArray[np.float64]

    def to_model(self) -> EstimateBatch:
        ships = [
            ShipEstimate(
                ship_id=int(self.ship_ids[i]),
                track_age=int(self.track_age[i]),
                y_pred=tuple(self.y_pred[i]),
                innovation=tuple(self.innovation[i]),
                innovation_cov=self.innovation_cov[i].tolist(),
                u=tuple(self.u[i]),
                z=tuple(self.z[i]),
            )
            for i in range(self.ship_ids.size)
        ]
        return EstimateBatch(
            fleet=self.fleet, filter_id=self.filter_id, step=self.step, time=self.time, ships=ships
        )

    @classmethod
    def from_model(cls, m: EstimateBatch) -> EstimateArrays:
        n = len(m.ships)

        def col(name: str) -> npt.NDArray[np.float64]:
            return np.array([getattr(s, name) for s in m.ships], dtype=float).reshape(n, 3)

        return cls(
            fleet=m.fleet,
            filter_id=m.filter_id,
            step=m.step,
            time=m.time,
            ship_ids=np.array([s.ship_id for s in m.ships], dtype=np.int64),
            track_age=np.array([s.track_age for s in m.ships], dtype=np.int64),
            y_pred=col("y_pred"),
            innovation=col("innovation"),
            innovation_cov=np.array([s.innovation_cov for s in m.ships], float).reshape(n, 3, 3),
            u=col("u"),
            z=col("z"),
        )


class DecodeError(ValueError):
    """A malformed estimate payload; ``reason`` is a short key used in the drop counters."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason


_MAGIC = b"FDIE"
_HEAD = struct.Struct("<4sHHIqdIH")  # magic, version, flags, filter, step, time, n, fleet len
_TRIU = np.triu_indices(3)
_FLOATS_PER_SHIP = 3 + 3 + 6 + 3 + 3
MAX_SHIPS_PER_BATCH = 100_000


def encode_estimates(b: EstimateArrays) -> bytes:
    """Binary form of an estimate batch: a fixed header, then int64 ids/ages and float64 rows.

    Layout (little-endian): ``<4sHHIqdIH`` header (magic ``FDIE``, schema version, flags,
    filter id, step, time [s], n ships, fleet-name length), the UTF-8 fleet name, ``int64[n]``
    ship ids, ``int64[n]`` track ages, then ``float64[n, 18]`` rows of y_pred (3), innovation (3),
    the upper triangle of S (xx, xy, xpsi, yy, ypsi, psipsi), u (3) and z (3).
    """
    fleet = b.fleet.encode()
    n = int(b.ship_ids.size)
    rows = np.concatenate(
        [
            b.y_pred.reshape(n, 3),
            b.innovation.reshape(n, 3),
            b.innovation_cov.reshape(n, 3, 3)[:, _TRIU[0], _TRIU[1]],
            b.u.reshape(n, 3),
            b.z.reshape(n, 3),
        ],
        axis=1,
    )
    head = _HEAD.pack(_MAGIC, SCHEMA_VERSION, 0, b.filter_id, b.step, b.time, n, len(fleet))
    return b"".join(
        [
            head,
            fleet,
            np.ascontiguousarray(b.ship_ids, dtype="<i8").tobytes(),
            np.ascontiguousarray(b.track_age, dtype="<i8").tobytes(),
            np.ascontiguousarray(rows, dtype="<f8").tobytes(),
        ]
    )


def decode_estimates(payload: bytes) -> EstimateArrays:
    """Parse and validate a binary estimate batch.

    Raises
    ------
    DecodeError
        With ``reason`` one of ``truncated``, ``bad_magic``, ``bad_version``, ``too_large``,
        ``bad_length``, ``bad_fleet``, ``bad_ids``, ``non_finite``, ``bad_covariance``.
    """
    if len(payload) < _HEAD.size:
        raise DecodeError("truncated", f"{len(payload)} bytes is shorter than the header")
    magic, version, _flags, filter_id, step, time, n, flen = _HEAD.unpack_from(payload)
    if magic != _MAGIC:
        raise DecodeError("bad_magic", f"magic {magic!r} is not {_MAGIC!r}")
    if version != SCHEMA_VERSION:
        raise DecodeError("bad_version", f"schema version {version}, expected {SCHEMA_VERSION}")
    if n > MAX_SHIPS_PER_BATCH:
        raise DecodeError("too_large", f"{n} ships in one batch (max {MAX_SHIPS_PER_BATCH})")
    expected = _HEAD.size + flen + 16 * n + 8 * _FLOATS_PER_SHIP * n
    if len(payload) != expected:
        raise DecodeError("bad_length", f"{len(payload)} bytes, header implies {expected}")
    off = _HEAD.size
    try:
        fleet = check_fleet_name(payload[off : off + flen].decode())
    except (UnicodeDecodeError, ValueError) as exc:
        raise DecodeError("bad_fleet", str(exc)) from None
    off += flen
    ids = np.frombuffer(payload, "<i8", n, off).astype(np.int64)
    off += 8 * n
    age = np.frombuffer(payload, "<i8", n, off).astype(np.int64)
    off += 8 * n
    rows = np.frombuffer(payload, "<f8", n * _FLOATS_PER_SHIP, off).reshape(n, _FLOATS_PER_SHIP)
    if step < 0 or (n and (ids.min() < 0 or age.min() < 0)):
        raise DecodeError("bad_ids", "negative step, ship id or track age")
    # publishers send ids in order; only an unordered batch needs the sort
    if n > 1 and not bool(np.all(ids[1:] > ids[:-1])) and np.unique(ids).size != n:
        raise DecodeError("bad_ids", "duplicate ship id in one batch")
    if not (np.isfinite(rows).all() and np.isfinite(time)):
        raise DecodeError("non_finite", "NaN or inf in the batch")
    cov = np.empty((n, 3, 3))
    cov[:, _TRIU[0], _TRIU[1]] = rows[:, 6:12]
    cov[:, _TRIU[1], _TRIU[0]] = rows[:, 6:12]
    if n:
        # Sylvester's criterion on the 3x3 stacks: leading minors all positive.
        a, b, c, d, e, f = (rows[:, 6 + i] for i in range(6))  # upper triangle, row-wise
        m1 = a
        m2 = a * d - b * b
        m3 = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
        if not ((m1 > 0).all() and (m2 > 0).all() and (m3 > 0).all()):
            raise DecodeError("bad_covariance", "innovation covariance not positive definite")
    return EstimateArrays(
        fleet=fleet,
        filter_id=int(filter_id),
        step=int(step),
        time=float(time),
        ship_ids=ids,
        track_age=age,
        y_pred=rows[:, 0:3].copy(),
        innovation=rows[:, 3:6].copy(),
        innovation_cov=cov,
        u=rows[:, 12:15].copy(),
        z=rows[:, 15:18].copy(),
    )


# ---------------------------------------------------------------- truth
class ShipTruth(_Message):
    """Simulator ground truth (evaluation only; the service never uses it)."""

    fleet: str
    ship_id: int
    step: int
    time: float
    eta: tuple[float, float, float] = Field(description="x [m], y [m], psi [rad]")
    nu: tuple[float, float, float] = Field(description="u [m/s], v [m/s], r [rad/s] (body)")
    eta_ref: tuple[float, float, float] = Field(description="Reference pose [m, m, rad]")


# ---------------------------------------------------------------- faults
class FaultCommand(_Message):
    """Change one local filter's model parameter by a relative amount from a time on.

    The real ship is unchanged: only the filter's model is wrong.
    """

    fleet: str = "default"
    filter_id: int = Field(ge=0)
    param: ParameterName
    change: float = Field(gt=-0.5, lt=0.5, description="Relative change, e.g. 0.005 = +0.5 %")
    at: float | None = Field(
        default=None, ge=0, description="Simulated time the fault starts [s]; None = now"
    )
    end: float | None = Field(default=None, ge=0, description="Time it is repaired [s]")

    @field_validator("fleet")
    @classmethod
    def _fleet(cls, v: str) -> str:
        return check_fleet_name(v)


class FaultAck(_Message):
    accepted: bool
    message: str
    command: FaultCommand | None = None
    start_step: int | None = Field(default=None, description="First step the fault acts on")


# ---------------------------------------------------------------- diagnosis
class TestResult(BaseModel):
    """A chi-square test: statistic, degrees of freedom, threshold at the test's alpha, p-value."""

    model_config = ConfigDict(extra="forbid")

    statistic: float
    dof: int
    threshold: float
    p_value: float
    alpha: float
    exceeded: bool


class FilterTestResult(TestResult):
    filter_id: int


class PhysicalTestResult(FilterTestResult):
    """1-dof local test of one physical parameter of one filter, with the estimated change."""

    param: str
    delta: float = Field(description="Estimated relative change of the parameter [-]")
    delta_ci: float = Field(description="Half-width of its 95 % interval [-]")
    detectable: float = Field(
        description="Smallest relative change this window detects with probability 0.9 [-]"
    )
    controls: list[int] = Field(
        default_factory=list,
        description="Filters whose scores of the same parameter served as control variates "
        "(a cross-filter contrast); empty: the filter's own score",
    )


class ConsistencyReport(BaseModel):
    """Classical consistency tests of one local filter over a window (Section 10.5.4)."""

    model_config = ConfigDict(extra="forbid")

    filter_id: int
    n_samples: int
    nis_mean: float = Field(description="Time-averaged NIS (Eq. 10.190); m = 3 expected")
    nis_bounds: tuple[float, float] = Field(description="[zeta1, zeta2] of Eq. 10.185")
    nis_p_value: float
    whiteness: TestResult = Field(description="Portmanteau over lags 1, 2, 5, 10 (10.191)")
    nme: TestResult = Field(description="Normalised mean error, chi2(3) (Eq. 10.189)")
    mse: float = Field(description="Mean squared innovation [m^2 + rad^2]")
    mse_reference: float
    mse_ratio: float
    mse_threshold: float = Field(description="Ratio above which the MSE test flags")
    mse_p_value: float = Field(
        description="One-sided p-value of the MSE ratio (sd from the reference's kurtosis)"
    )
    failed: list[str] = Field(description="Which of nis, whiteness, nme, mse failed")


class ArmaxCheck(BaseModel):
    """A filter's exact ARMAX form from its descriptor beside the fitted model (theta0).

    Exact: the descriptor's model linearised at a straight cruise at the reference's median
    surge speed, its steady-state Kalman gain, ``scipy.signal.ss2tf`` (core.armax). Fitted:
    the own-output body-frame model on the reference. Compared: the first Markov parameters,
    which a fitted ARMAX must reproduce whatever its AR order -- the innovation gain C A K
    (flag) and the input gain C B (reported; poorly identified from slowly varying inputs).
    """

    model_config = ConfigDict(extra="forbid")

    filter_id: int
    surge_speed: float = Field(description="Operating point of the linearisation [m/s]")
    denominator: list[float] = Field(description="D(z) of the exact form, powers of z^-1")
    exact_input_gain: list[float] = Field(description="diag C B [m/N, m/N, rad/(N m)]")
    fitted_input_gain: list[float]
    exact_innovation_gain: list[float] = Field(description="diag C A K [-]")
    fitted_innovation_gain: list[float]
    disagreement: float = Field(
        description="Largest relative difference of the innovation gains [-]"
    )
    agrees: bool = Field(description="disagreement <= the tolerance: descriptor matches")


class CalibrationInfo(BaseModel):
    model_config = ConfigDict(extra="forbid")

    reference_steps: tuple[int, int] = Field(description="First and last step of the reference")
    n_samples: int
    p_fused: int
    p_bank: int
    lag_depth_fused: int = Field(description="I of Eq. 10.199 for the fused test [steps]")
    lag_depth_bank: list[int] = Field(description="I per bank filter (-1: not calibrated)")
    lag_depth_physical: list[int] = Field(
        default_factory=list, description="I per filter of the physical test (-1: none)"
    )
    lag_reason: str = Field(description="Why the fused test's I (Eq. 10.199)")
    lag_reason_bank: list[str] = Field(default_factory=list)
    window_steps: float = Field(
        0.0, description="T: steps one window spans per track; lags weighted 1 - m/T [steps]"
    )
    armax: list[ArmaxCheck] = Field(default_factory=list)
    target: Literal["F", "Z"]
    channels: list[str]
    ar_basis: Literal["increments", "levels"]


class Diagnosis(BaseModel):
    """The report of one test window for a fleet."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    schema_version: int = SCHEMA_VERSION
    fleet: str
    window_index: int
    window_start: float = Field(description="Simulated time of the window's first sample [s]")
    window_end: float = Field(description="Simulated time of the window's last sample [s]")
    step_end: int
    n_samples: int
    alarm: bool
    global_: TestResult | None = Field(
        alias="global",
        description="The fused global chi-square test (Eq. 10.200); null when the service runs "
        "with the fused test off (--no-fused-test)",
    )
    fused_scale: float | None = Field(
        None,
        description="Variance factor of the fused tests, measured on the fault-free windows "
        "of the validation period after the reference and refined in the learning period "
        "(>= 1); their statistics are divided by it; null while validating (the fused test "
        "then raises no alarm) or with the fused test off",
    )
    fused_ratio: float | None = Field(
        None,
        description="The window's unscaled fused global statistic over its dof, t / dof "
        "(what the validation and learning periods learn from); null with the fused test off",
    )
    fused_null: Literal["chi2", "empirical"] | None = Field(
        None,
        description="Null distribution behind the fused global test's p-value: 'chi2' "
        "(t / fused_scale as chi2(dof)) or 'empirical' (the predictive null of the learned "
        "windows' log t / dof; the reported statistic is the chi2(dof) value with that "
        "p-value); null with the fused test off",
    )
    fused_rules: list[int] = Field(
        default_factory=list,
        description="Filters (rules) the fused tests covered in this window: those whose "
        "consequents it informs at >= fused_min_rule_share of the reference's rate; "
        "sensitivity and minmax hold these filters only",
    )
    isolated: list[int] = Field(description="Filter ids judged faulty, most significant first")
    raised_by: list[str] = Field(description="Tests over threshold, e.g. 'bank:2', 'global'")
    bank: list[FilterTestResult] = Field(
        description="Per-filter detection test (own-measurement model, own-increment directions)"
    )
    bank_global: list[FilterTestResult] = Field(
        default_factory=list, description="Per-filter global test over all its consequents"
    )
    sensitivity: list[FilterTestResult]
    minmax: list[FilterTestResult]
    physical: list[PhysicalTestResult] = Field(
        default_factory=list, description="Physical-parameter tests (with --physical)"
    )
    consistency: list[ConsistencyReport] = Field(
        default_factory=list, description="NIS, whiteness, NME and MSE per filter (baselines)"
    )
    status: dict[str, FilterStatus]
    summary: str


class AlarmEvent(_Message):
    fleet: str
    filter_id: int
    window_index: int
    window_end: float
    status: FilterStatus
    raised_by: list[str]
    summary: str


class StatusChange(_Message):
    """A filter's status changed: stored (REST ``.../alarms``), sent on the event stream
    (SSE ``status``) and reflected in ``fdi/{fleet}/health/{filter}`` on Zenoh.

    ``previous`` -> ``status``: calibrating -> healthy when the reference period ends,
    healthy -> faulty when a window isolates the filter, faulty -> healthy when a window no
    longer does, anything -> calibrating when a recalibration starts.
    """

    fleet: str
    filter_id: int
    previous: FilterStatus
    status: FilterStatus
    window_index: int | None = Field(None, description="Window that decided it (None: none)")
    window_end: float | None = Field(None, description="End of that window [s]")
    raised_by: list[str] = Field(default_factory=list)
    summary: str = ""


class FilterHealth(BaseModel):
    """One local filter's health and latest statistics (REST ``.../filters`` and Zenoh
    ``fdi/{fleet}/health/{filter}``)."""

    fleet: str
    filter_id: int
    status: FilterStatus
    cell_centre: tuple[float, float] = Field(description="Centre of the filter's cell [m]")
    window_index: int | None = Field(None, description="Window of the latest statistics")
    window_end: float | None = Field(None, description="End of that window [s]")
    bank: FilterTestResult | None = None
    bank_global: FilterTestResult | None = None
    sensitivity: FilterTestResult | None = None
    minmax: FilterTestResult | None = None
    physical: list[PhysicalTestResult] = Field(default_factory=list)


# ---------------------------------------------------------------- REST API bodies
class IngestInfo(BaseModel):
    received: int
    processed: int
    dropped: dict[str, int] = Field(description="Dropped messages by reason")
    dropped_total: int
    queue_depth: int
    queue_capacity: int
    queue_bytes: int = Field(0, description="Payload bytes waiting in the ingest queue [B]")
    queue_bytes_capacity: int = Field(0, description="Byte bound of the ingest queue [B]")
    samples_per_s: float = Field(description="(filter, ship) samples ingested, last 10 s [1/s]")
    samples_total: int = Field(0, description="(filter, ship) samples ingested since start")


class Health(BaseModel):
    status: str = "ok"
    version: str
    instance: str = Field(description="This instance's id (its Zenoh liveliness token)")
    uptime_s: float = Field(description="Seconds since the service started [s]")
    ingest: IngestInfo
    fleets: list[str]


class FleetInfo(BaseModel):
    fleet: str
    n_filters: int
    grid: Grid
    cell_spread: float = Field(description="Membership spread v [m]")
    state: str = Field(description="calibrating | monitoring")
    samples_seen: int
    windows: int
    restarts: int = Field(description="Times the source's step count restarted")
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


class Tracks(BaseModel):
    fleet: str
    every_steps: int = Field(description="Steps between kept points [steps]")
    ships: list[ShipTrack]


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
