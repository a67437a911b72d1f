"""What the monitor reports: test results, consistency, calibration, the diagnosis of a
window, alarms, status changes and filter health."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from .base import SCHEMA_VERSION, FilterStatus, _Message, alarm_id

__all__ = [
    "TestResult",
    "FilterTestResult",
    "PhysicalTestResult",
    "SensorTestResult",
    "TuningTestResult",
    "ConsistencyReport",
    "ArmaxCheck",
    "CalibrationInfo",
    "Diagnosis",
    "AlarmEvent",
    "FleetNotice",
    "NoticeKind",
    "StatusChange",
    "FilterHealth",
]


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


class TuningTestResult(FilterTestResult):
    """Local test of one filter's tuning against the reference: its innovations' size against
    the S it reports (mean log NIS), their correlation at lag 1 and at lags 2-10, the size of
    that S (mean log det S): 4 dof; 8 where the filter's kind has noise twins, with the four
    scores' contrasts against its nominal twin on the same measurements."""

    size_ratio: float = Field(
        description="The innovations' squared size against the reported S, relative to the "
        "reference's: exp(change of the mean log NIS); 1 = as in the reference [-]"
    )
    size_ratio_ci: tuple[float, float] = Field(description="Its 95 % interval [-]")
    lag1: float = Field(
        description="Change of the mean lag-1 cosine of the whitened innovations (one cycle "
        "apart) against the reference's; < 0: the gain is too high, > 0: too low [-]"
    )
    lag1_ci: float = Field(description="Half-width of its 95 % interval [-]")
    lag_long: float | None = Field(
        None,
        description="Change of the mean cosine of each whitened innovation against the "
        "track's earlier ones at lags 2-10 (weights 0.8^(j-2)); a gain off by a factor "
        "leaves a correlation at every lag: < 0 too high, > 0 too low. None in reports "
        "made before this score [-]",
    )
    lag_long_ci: float | None = Field(None, description="Half-width of its 95 % interval [-]")
    s_ratio: float = Field(
        description="The reported S against the reference's, per channel: exp(change of the "
        "mean log det S / m); > 1: the filter now claims more uncertainty [-]"
    )
    s_ratio_ci: tuple[float, float] = Field(description="Its 95 % interval [-]")
    noise_kind: Literal["q_scale", "r_scale"] | None = Field(
        default=None,
        description="Which noise scaling of the filter explains the change: q_scale (its "
        "process noise Q) or r_scale (its measurement noise R); None: none does alone, the "
        "two fit alike, or the kind has no noise twins (noise_note says which)",
    )
    noise_scale: float | None = Field(
        default=None,
        description="The factor of that noise against the reference's (of the better-fitting "
        "kind where none is named), from the noise twins [-]",
    )
    noise_scale_ci: tuple[float, float] | None = Field(
        default=None, description="Its 95 % interval, within 1/64 ... 64 [-]"
    )
    noise_misfit: float | None = Field(
        default=None,
        description="How far the best scaling is from explaining the scores' change: chi2 "
        "with p - 1 dof (p = 8: the 4 scores and their contrasts with the nominal twin; 1 "
        "factor) where it is the right one [-]",
    )
    noise_note: str | None = Field(default=None, description="Why no noise is named")


class SensorTestResult(FilterTestResult):
    """Local test of the sensor a filter uses, against the other filters that track the same
    ships (fdi_service.monitor.families.sensor): a position bias, an angle bias where the
    filters measure heading or course (4 dof, else 3) and a latency of its reports,
    estimated with their 95 % intervals."""

    bias_x: float = Field(description="Estimated position bias east of the sensor [m]")
    bias_y: float = Field(description="Estimated position bias north [m]")
    bias_ci: tuple[float, float] = Field(description="Half-widths of their 95 % intervals [m]")
    bias_psi: float | None = Field(
        default=None,
        description="Estimated bias of its angle channel (heading psi, or course) [rad]; None "
        "where the filter measures no angle",
    )
    bias_psi_ci: float | None = Field(
        default=None, description="Half-width of its 95 % interval [rad]"
    )
    latency: float = Field(description="Estimated latency of its reports [s]")
    latency_ci: float = Field(description="Half-width of its 95 % interval [s]")
    fault_kind: Literal["bias_x", "bias_y", "bias_psi", "latency"] | None = Field(
        default=None,
        description="The kind a fired test names (a position bias only, an angle bias only "
        "or a latency only explains it); None: not fired, or no one alone explains it",
    )
    explained_by: int | None = Field(
        default=None,
        description="A fired test that the strongest fired sensor test explains (its filter "
        "shares ships with that sensor's): not isolated",
    )
    mirrored_by: list[int] = Field(
        default_factory=list,
        description="Fired tests whose bias estimate is this one's mirror within their "
        "intervals: sensors that share their ships, so a bias of this one reads as the "
        "opposite bias of those; the tests cannot tell which is biased",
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
    lag_depth_tuning: list[int] = Field(
        default_factory=list, description="I per filter of the tuning test (-1: none)"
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
    dropped: list[str] = Field(
        default_factory=list,
        description="Regressors the reference did not identify (zero, e.g. the inputs of a "
        "filter that has none, or collinear): dropped from the model and not tested",
    )
    unmonitored: dict[str, str] = Field(
        default_factory=dict, description="Filters no test covers, with the reason"
    )
    sensor_untested: dict[str, str] = Field(
        default_factory=dict,
        description="Filters whose sensor test is not calibrated, with the reason (e.g. one "
        "shared feed)",
    )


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
    tuning: list[TuningTestResult] = Field(
        default_factory=list,
        description="Tuning tests: innovation size and lag-1 correlation (with --tuning)",
    )
    sensor: list[SensorTestResult] = Field(
        default_factory=list,
        description="Sensor tests: each filter's outputs against the others' on shared ships "
        "(with --sensor-test)",
    )
    consistency: list[ConsistencyReport] = Field(
        default_factory=list, description="NIS, whiteness, NME and MSE per filter (baselines)"
    )
    status: dict[str, FilterStatus]
    summary: str
    incomplete_shards: list[int] = Field(
        default_factory=list,
        description="A sharded deployment's: the shards whose sums are missing from this "
        "window (down, restarted or behind); such a window is not tested and its filters "
        "are unmonitored",
    )


class AlarmEvent(_Message):
    fleet: str
    filter_id: int
    window_index: int
    window_end: float
    status: FilterStatus
    raised_by: list[str]
    summary: str

    @property
    def alarm_id(self) -> str:
        """``fleet:window:filter`` (``unisolated`` for -1): the same for every copy of one
        alarm. A standby aggregator that takes over may put an alarm the failed one put just
        before it died; a subscriber keeps the first of an id. Derived from the fields, not
        sent: readers of schema version 3 parse the message as before."""
        return alarm_id(self.fleet, self.window_index, self.filter_id)


NoticeKind = Literal[
    "descriptor_changed",
    "descriptor_confirmed",
    "second_source",
    "source_takeover",
    "slices_mismatch",
]


class FleetNotice(_Message):
    """Something an operator should know that is not a fault of a filter, on
    ``fdi/{fleet}/alarms/notice`` (Zenoh) and the event stream (SSE ``notice``).

    - ``descriptor_changed``: a changed descriptor of a calibrated filter is held; the filter
      stays monitored on the calibrated one (the Operations page, "changed descriptors");
    - ``descriptor_confirmed``: its source put it again: applied, the fleet recalibrates;
    - ``second_source``: a second publisher (another source id) sends a filter's batches;
      they are dropped as ``other_source``;
    - ``source_takeover``: a new source took a filter over from a silent one (a publisher
      that restarted);
    - ``slices_mismatch`` (version 4): an aggregator of N shards sees a filter's batches cut
      in a number of slices that is not N: shard K subscribes to slice K of N only, so the
      shards get none of them (start the publisher with ``--slices N``, or none).
    """

    fleet: str
    kind: NoticeKind
    filter_id: int | None = Field(None, description="The filter it concerns (None: the fleet)")
    step: int = Field(description="The fleet's last processed step when it happened [steps]")
    source: str | None = Field(None, description="The source id concerned (16 hex digits)")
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
    tuning: TuningTestResult | None = None
    sensor: SensorTestResult | None = None
    note: str | None = Field(
        None,
        description="Why the filter is unmonitored (its calibration's reason), or a changed "
        "descriptor held for it",
    )
