"""Messages -> arrays -> core -> reports. Per-fleet state; no I/O of its own.

For each fleet the monitor

1. aligns the estimate batches of every local filter per step (a step is processed when all
   filters of the grid have reported it, or when a batch ``max_delay_steps`` newer arrives);
2. keeps per (filter, ship) track the last outputs (heading unwrapped), innovation and input;
3. builds the TS-ARMAX regressors of every sample and, during the reference period, stores
   them; at the end of the reference period it fits theta0 and calibrates S and M
   (:mod:`fdi_service.core`);
4. afterwards accumulates running sums of the primary residuals and, per window of N samples
   pooled over ships, runs the tests and returns a :class:`~fdi_service.schema.Diagnosis`.

Tests per window (alpha = family-wise significance):

- the alarm families, which share alpha (Bonferroni across and within them):

  * the bank -- for each local filter its own body-frame model of its next measured
    increment (core.surrogate.body_regressors) and the *marginal* chi-square test of the
    primary residual's six own-increment components, chi2(6) (core.lsa, module docstring:
    the sensitivity test on the full 84-dim S over-rejects);
  * with ``physical``, the physical-parameter test (fdi_service.models.twins): per filter and
    parameter the marginal 1-dof score test -- against the same parameter's scores of the
    filters that share its ships (core.contrast), isolated step-down -- with the estimated
    change and the smallest change the window detects with probability 0.9, at weighted
    Bonferroni levels (core.allocation);
  * with ``fused_alarm``, the fused global chi-square (Eq. 10.200);

- the fused global test, and the sensitivity (Eq. 10.203) and min-max (Eq. 10.212) tests of
  each rule's parameters in the fused model (at alpha / L), are computed and reported in
  every window, as are the bank's 84-dof global tests and the consistency tests. Their
  Cov(X) takes the window's own S with target Z (core.lsa.window_own_covariance) and, after
  the validation period (``fused_validation_steps``), the factor measured there and refined
  until ``fused_learning_steps`` (``fused_scale``); until then the fused test raises no
  alarm. With ``fused_null`` "empirical" (the default) the global test's p-value comes from
  the same windows' learned null (core.null). They cover the rules the
  window informs (``fused_min_rule_share``, ``fused_rules``).

Isolated filters: those with a fired test of the alarm families, ranked by their most
significant test's Bonferroni-adjusted p-value; ``raised_by`` lists the fired tests
(``bank:2``, ``physical:2:d11``, ``global``). If only the fused test fired (``fused_alarm``),
the rules whose min-max (else sensitivity) test fired are isolated. Without an alarm the
summary says which parameter changes the window could have revealed.

At the end of the reference each filter's exact ARMAX form is derived from its descriptor
(core.armax) and compared with the fitted own-output model (CalibrationInfo.armax).
"""

from __future__ import annotations

import dataclasses
import logging
import pickle
from collections import defaultdict, deque
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

import numpy as np
import numpy.typing as npt
from scipy import special

from .core.allocation import power_levels
from .core.armax import exact_armax, steady_state_gain
from .core.consistency import (
    WHITENESS_LAGS,
    ConsistencySums,
    consistency_tests,
    whiten,
)
from .core.contrast import (
    common_rows,
    contrast,
    contrast_sets,
    control_weights,
    filter_covariances,
)
from .core.errors import CalibrationError
from .core.fusion import weights, wrap_angle
from .core.lsa import (
    Calibration,
    ChiSquareResult,
    LocalTests,
    calibrate,
    calibrate_window_lags,
    chi2_result,
    information_shares,
    window_own_covariance,
    window_statistics,
)
from .core.null import LearnedNull
from .core.surrogate import (
    HISTORY,
    N_BODY,
    FusedSurrogate,
    LocalSurrogate,
    body_regressors,
    channel_indices,
    cross_fitted_primary,
    fit_fused,
    fit_local,
    fused_rows,
    rotate_to_body,
)
from .models.kinds import model_kind
from .models.twins import TwinBank, score
from .schema import (
    PHYSICAL_PARAMETERS,
    ArmaxCheck,
    CalibrationInfo,
    ConsistencyReport,
    Diagnosis,
    EstimateArrays,
    FilterDescriptor,
    FilterHealth,
    FilterStatus,
    FilterTestResult,
    PhysicalTestResult,
    StatusChange,
    TestResult,
)

log = logging.getLogger(__name__)
_G = TypeVar("_G", bound=np.generic)
_WLAG = max(WHITENESS_LAGS)
_Z90 = float(-special.ndtri(0.1))
#: largest relative difference of the innovation gains for "descriptor agrees": fault-free
#: 0.5 % (figure-eight, 4 filters); a descriptor whose m11 is 30 % off shows 7.4 %, d11 9 %
ARMAX_TOLERANCE = 0.03
#: a parameter whose smallest detectable change exceeds this is reported as not revealed
BLIND_CHANGE = 0.05
#: how long steps wait for filters whose descriptor has not come yet [steps]
DESCRIPTOR_WAIT_STEPS = 100
#: a batch this many steps behind the newest processed step means its source restarted
RESTART_GAP = 50
#: successive steps every filter must send before a restart or a jump of the step count is
#: taken (a replay of old batches, or a bad sender's far-off step, must not reset the tracks)
CONFIRM_STEPS = 5
#: the fused track of every ship is kept every TRACK_EVERY steps, TRACK_STEPS records
TRACK_EVERY = 5
TRACK_STEPS = 240
#: options that shape the calibrated models: changing one needs a new calibration
CALIBRATION_FIELDS = (
    "window",
    "target",
    "channels",
    "bank_target",
    "bank_channels",
    "ar_basis",
    "frame",
    "lag_depth",
    "max_lag",
    "physical",
    "fused_test",
    "fused_validation_steps",
    "fused_learning_steps",
    "fused_min_rule_share",
)
#: version of FleetMonitor.export_state's format; a saved state of another is not restored
STATE_FORMAT = 6
#: folds of the bank's cross-fitted reference residuals (core.surrogate.cross_fitted_primary)
BANK_FOLDS = 5
Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class MonitorConfig:
    """Options of the method (README "Method options").

    alpha : family-wise significance of the detection tests [-].
    window : N, samples pooled over ships per test window (fused samples) [-].
    calibration_steps : length of the reference period [steps].
    calibration_start : first step of the reference period; None = first usable step.
    warmup : track age before a track's samples count [steps].
    target : residual target of the fused test, "F" (fused output) or "Z" (measurement).
    channels : output channels of the fused test.
    bank_target : "output" (own next output) or "measurement" (own next measurement).
    bank_channels : output channels of the bank tests.
    ar_basis : "increments" or "levels" (see core.surrogate); the fused model's AR basis in
        the earth frame.
    frame : "body" (default) or "earth": the frame of the fused model's regressors and target.
        "earth" is the chapter's; "body" rotates each ship's data into the fuzzy-weighted
        heading of its filters first (see core.surrogate.rotate_to_body).
    lag_depth : fixed I of Eq. 10.199, or None to choose it from the data.
    max_lag : largest data-chosen I.
    max_delay_steps : how far a step may lag behind the newest before it is processed.
    fused_test : fit the fused TS-ARMAX model and run its global, sensitivity and min-max
        tests (on by default). Its parameters grow as L (C q + 2), so it costs O(L^2) per
        sample and O(L^4) per window (the min-max test of every filter): an 8 x 8 grid has
        p = 1,472. Off, the alarm family (per-filter bank, physical test) is unchanged and
        the cost is linear in the number of filters; the report's ``global`` is then null
        and its sensitivity and min-max lists empty.
    reference_samples : most fused samples the reference period keeps [-]. A larger fleet
        keeps whole tracks of a fixed subset of its ships (by a hash of the ship id), so the
        calibration's memory does not grow with the fleet (1,000 ships x 16 filters over 100
        steps needed 4 GB); the 8-ship default setting keeps everything (12,000 samples).
    stride : samples between the ends of consecutive windows; None = N (tumbling windows),
        a divisor of N for sliding windows (e.g. N = 2000, stride = 500: a report every 500
        samples on the last 2000).
    physical : run the physical-parameter test (fdi_service.models.twins): per filter and parameter
        a 1-dof test, the estimated relative change and the smallest detectable change; it joins
        the alarm family (then the bank and it get alpha / 2 each). It doubles the cost.
    physical_levels : how the physical family's alpha is split over its L x 9 tests:
        "power" (default) spends it where the window can see a change of ``physical_design``
        (weighted Bonferroni, fdi_service.core.allocation; a tenth of it stays uniform),
        "uniform" gives each test alpha / (L 9).
    physical_design : the relative parameter change the "power" levels are tuned for [-]
        (0.005: +-0.5 %).
    physical_contrast : test each filter's physical score against the same parameter's
        scores of the filters that share its ships (control variates, removing the ships'
        common random motion; fdi_service.core.contrast) where the calibration has them;
        off, every filter is tested on its own score.
    fused_alarm : whether the fused global test joins the alarm family. Off by default
        (benchmarks/RESULTS.md: with the learned null both targets hold their level, but with
        independent sensors they add no power to the bank and the physical test); the fused
        tests are still computed and reported in every window.
    fused_validation_steps : length of the fused test's validation period after the reference
        [steps]; 0: none. The fault-free windows closing in it measure the fused statistic's
        out-of-sample variance factor c = max(1, mean of X^T V^-1 X / dof), which then
        divides the fused tests' statistics (the report's ``fused_scale``; null while
        validating, when the fused test raises no alarm). Why: the windows after any
        reference differ from it by more than the reference itself shows (it is the data
        the model was fitted on; its cross-validated folds run at 0.6-0.9 of their dof, the
        windows after it at 1.05-1.25), so no figure of the reference alone predicts it.
    fused_learning_steps : after the validation period the factor keeps learning: every
        alarm-free window closing up to this many steps after the reference joins the mean
        (the report's ``fused_scale`` follows it), later windows leave it fixed [steps]. A
        factor from the 2000 validation steps alone (8 windows of 2000) is noisy: on the
        eight it left the fused false-alarm rate at 0.022 at alpha = 1 %, learning up to 8000
        steps brought it to 0.012 (12 realisations, 56 windows each, offline). A fault that
        no test detects in the learning period widens the factor (the fused tests, nearly
        blind to such faults, do not see it either).
    fused_min_rule_share : the fused tests of a window cover only the rules (cells) whose
        consequents it informs at least this share of the reference's rate [-]
        (core.lsa.information_shares; the report's ``fused_rules``; at least the best
        informed one); 0: every rule.
    fused_null : the fused global test's null once validated: "chi2" takes t / c as
        chi2(dof) (c = ``fused_scale``); "empirical" (default) takes the p-value of the
        window's t / dof from the predictive null of the validation and learning windows'
        log t / dof (core.null.LearnedNull; the report's ``fused_null``), reported as the
        chi2(dof) value with that p-value (until 3 windows are learned, and with
        ``fused_validation_steps`` = 0, which learns nothing: "chi2"). Why: with
        target F, t / dof varies from window to window about twice as much as chi2(dof)
        says (core.null), and the factor alone left 9-10 % false alarms at alpha = 1 %;
        with target Z and a shared sensor 2.9-4.9 %, the empirical null 1.3-1.8 % (384
        windows per cell, core.null). The sensitivity and min-max tests keep the chi2 form
        with the factor (they only rank rules).
    fused_null_dof : cap on the dof of the empirical null's Student t (core.null: the
        windows' heavier-than-normal tails and drift, which the learned windows do not show).
        With 6, at alpha = 1 % on 384 windows per cell: F 0.000-0.005 in every setting, Z
        0.000-0.003 with independent sensors (conservative) and 0.013-0.018 with a shared
        sensor (no cap: 0.021-0.026) [-].
    """

    alpha: float = 0.01
    window: int = 2000
    calibration_steps: int = 1500
    calibration_start: int | None = None
    warmup: int = 300
    target: Literal["F", "Z"] = "Z"
    channels: tuple[str, ...] = ("x", "y", "psi")
    bank_target: Literal["output", "measurement"] = "measurement"
    bank_channels: tuple[str, ...] = ("x", "y", "psi")
    ar_basis: Literal["increments", "levels"] = "increments"
    frame: Literal["body", "earth"] = "body"
    lag_depth: int | None = None
    max_lag: int = 200
    max_delay_steps: int = 3
    reference_samples: int = 40_000
    fused_test: bool = True
    fused_alarm: bool = False
    fused_validation_steps: int = 2000
    fused_learning_steps: int = 8000
    fused_min_rule_share: float = 0.1
    fused_null: Literal["chi2", "empirical"] = "empirical"
    fused_null_dof: float = 6.0
    stride: int | None = None
    physical: bool = False
    physical_levels: Literal["power", "uniform"] = "power"
    physical_design: float = 0.005
    physical_contrast: bool = True

    def __post_init__(self) -> None:
        if not 0 < self.physical_design < 1:
            raise ValueError(f"physical_design must lie in (0, 1), got {self.physical_design}")
        if not 0 <= self.fused_min_rule_share < 1:
            raise ValueError(
                f"fused_min_rule_share must lie in [0, 1), got {self.fused_min_rule_share}"
            )
        if self.fused_learning_steps < 0:
            raise ValueError(f"fused_learning_steps must be >= 0, got {self.fused_learning_steps}")
        if self.fused_null not in ("chi2", "empirical"):
            raise ValueError(f"fused_null must be chi2 or empirical, got {self.fused_null!r}")
        if not self.fused_null_dof >= 1:
            raise ValueError(f"fused_null_dof must be >= 1, got {self.fused_null_dof}")
        if self.fused_validation_steps < 0:
            raise ValueError(
                f"fused_validation_steps must be >= 0, got {self.fused_validation_steps}"
            )

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready options (tuples as lists)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in vars(self).items()}

    @classmethod
    def from_dict(cls, body: dict[str, Any]) -> MonitorConfig:
        """Inverse of :meth:`as_dict`; unknown keys are an error (ValueError)."""
        names = {f.name for f in dataclasses.fields(cls)}
        extra = set(body) - names
        if extra:
            raise ValueError(f"unknown monitor options: {sorted(extra)}")
        args: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in body.items()}
        return cls(**args)

    def calibration_key(self) -> dict[str, Any]:
        """The options a calibration depends on (CALIBRATION_FIELDS)."""
        d = self.as_dict()
        return {k: d[k] for k in CALIBRATION_FIELDS}


class Rejected(ValueError):
    """A batch the monitor cannot use; ``reason`` is the drop counter's key."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def _fields(r: ChiSquareResult) -> dict[str, float | int | bool]:
    return dict(
        statistic=r.statistic,
        dof=r.dof,
        threshold=r.threshold,
        p_value=r.pvalue,
        alpha=r.alpha,
        exceeded=r.exceeded,
    )


def _result(r: ChiSquareResult) -> TestResult:
    return TestResult.model_validate(_fields(r))


def _filter_result(r: ChiSquareResult, filter_id: int) -> FilterTestResult:
    return FilterTestResult.model_validate({**_fields(r), "filter_id": filter_id})


def _log_pvalue(r: TestResult) -> float:
    """log P(chi2 > t): ranks tests whose p-values underflow to 0."""
    return chi2_logsf(r.statistic, r.dof)


def chi2_logsf(x: float, dof: int) -> float:
    """log P(chi2(dof) > x), finite where the p-value underflows.

    Below ~1e-300 it uses the asymptotic series of the upper incomplete gamma function,
    log Gamma(a, y) = (a - 1) log y - y + log(1 + (a-1)/y + (a-1)(a-2)/y^2) - log Gamma(a)
    with a = dof / 2, y = x / 2 (relative error O(a^3 / y^3): y > 690 there, so it ranks
    tests correctly; at 92 dof and p ~ 1e-253 it is off by 3e-7 relative; scipy.stats.chi2.logsf
    returns -inf there, so the tests it ranked were tied).
    """
    q = float(special.chdtrc(dof, x))
    if q > 1e-300:
        return float(np.log(q))
    a, y = 0.5 * dof, 0.5 * x
    series = 1.0 + (a - 1) / y + (a - 1) * (a - 2) / (y * y)
    return float((a - 1) * np.log(y) - y + np.log(series) - special.gammaln(a))


def validation_ratio(d: Diagnosis) -> float | None:
    """A window's contribution to the fused validation: its unscaled global statistic / dof
    (the report's ``fused_ratio``), or None if it has no fused test or an alarm (a fault
    must not set the factor or the null)."""
    if d.fused_ratio is None or d.alarm or not d.fused_ratio > 0:
        return None
    return d.fused_ratio


def learning_ratio(cfg: MonitorConfig, d: Diagnosis, ref_end: int) -> float | None:
    """A window's contribution to the fused factor after the validation: as
    :func:`validation_ratio`, for windows closing up to ``fused_learning_steps`` after the
    reference (step ``ref_end``); None after it, or with no validation."""
    horizon = max(cfg.fused_learning_steps, cfg.fused_validation_steps)
    if cfg.fused_validation_steps == 0 or d.step_end - ref_end > horizon:
        return None
    return validation_ratio(d)


def kept_ships(ship_ids: IntArray, fraction: float) -> npt.NDArray[np.bool_]:
    """Which ships a reference keeping ``fraction`` of the fleet keeps: a fixed subset,
    by a multiplicative hash of the ship id (the same ships at every step: whole tracks)."""
    if fraction >= 1.0:
        return np.ones(ship_ids.shape, bool)
    h = (ship_ids.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(11)
    return np.asarray(h.astype(np.float64) * 2.0**-53 < fraction)


@dataclass(frozen=True)
class ContrastCalibration:
    """One cross-filter contrast of the physical test (fdi_service.core.contrast), kept
    under (tested filter, filter isolated first and left out of the controls, or None)."""

    controls: tuple[int, ...]
    beta: Array  # (len(controls), P)
    cal: Calibration  # of the contrast rows


class _Store:
    """Reference rows of one model (lists of arrays, concatenated at calibration)."""

    def __init__(self) -> None:
        self.parts: dict[str, list[npt.NDArray[Any]]] = defaultdict(list)

    def add(self, **arrays: npt.NDArray[Any]) -> None:
        for k, v in arrays.items():
            self.parts[k].append(v)

    def get(self, key: str) -> npt.NDArray[Any]:
        return np.concatenate(self.parts[key], axis=0)

    @property
    def n(self) -> int:
        return int(sum(a.shape[0] for a in self.parts.get("track", [])))


def _total(arrays: list[Array | None]) -> Array | None:
    present = [a for a in arrays if a is not None]
    return np.sum(present, axis=0) if present else None


@dataclass
class WindowSums:
    """Running sums of one block of samples (or of a window: merged blocks); all add."""

    index: int = 0
    fused_sum: Array | None = None
    fused_gram: Array | None = None
    fused_outer: Array | None = None  # sum_k H_k H_k^T (core.lsa.window_own_covariance)
    fused_n: int = 0
    bank_sum: dict[int, Array] = field(default_factory=dict)
    bank_gram: dict[int, Array] = field(default_factory=dict)
    bank_n: dict[int, int] = field(default_factory=dict)
    consistency: dict[int, ConsistencySums] = field(default_factory=dict)
    phys_sum: dict[int, Array] = field(default_factory=dict)
    phys_gram: dict[int, Array] = field(default_factory=dict)
    phys_n: dict[int, int] = field(default_factory=dict)
    t_start: float | None = None
    t_end: float = 0.0
    step_end: int = 0

    @classmethod
    def merged(cls, blocks: list[WindowSums], index: int) -> WindowSums:
        """The sums of consecutive blocks (a sliding window); all sums add."""

        def add(dicts: list[dict[int, Any]]) -> dict[int, Any]:
            out: dict[int, Any] = {}
            for d in dicts:
                for k, v in d.items():
                    out[k] = v if k not in out else out[k] + v
            return out

        return cls(
            index=index,
            fused_sum=_total([b.fused_sum for b in blocks]),
            fused_gram=_total([b.fused_gram for b in blocks]),
            fused_outer=_total([b.fused_outer for b in blocks]),
            fused_n=sum(b.fused_n for b in blocks),
            bank_sum=add([b.bank_sum for b in blocks]),
            bank_gram=add([b.bank_gram for b in blocks]),
            bank_n=add([b.bank_n for b in blocks]),
            consistency=add([b.consistency for b in blocks]),
            phys_sum=add([b.phys_sum for b in blocks]),
            phys_gram=add([b.phys_gram for b in blocks]),
            phys_n=add([b.phys_n for b in blocks]),
            t_start=blocks[0].t_start,
            t_end=blocks[-1].t_end,
            step_end=blocks[-1].step_end,
        )


def _as_slice(idx: npt.NDArray[np.intp]) -> slice | npt.NDArray[np.intp]:
    """``idx`` as a slice when it is a run of consecutive slots (the usual batch: every ship
    of a cell in slot order), so that the rings are shifted in place instead of gathered and
    scattered (a third of the ring cost at 1,000 ships)."""
    n = idx.size
    if n and idx[-1] - idx[0] == n - 1 and (n < 2 or bool(np.all(np.diff(idx) == 1))):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


class TrackRings:
    """The last steps of every (row, ship) track: outputs, innovations, inputs, whitened
    innovations, and how many contiguous steps each track has.

    A row is a local filter in :class:`FleetMonitor` (or a variant of one in the benchmark).
    Index ``HISTORY`` of ``hy``/``he``/``hu`` (``_WLAG`` of ``hw``) is the current step.
    """

    def __init__(self, n_rows: int) -> None:
        self.hy = np.zeros((n_rows, 0, HISTORY + 1, 3))  # heading unwrapped along the track
        self.he = np.zeros((n_rows, 0, HISTORY + 1, 3))
        self.hu = np.zeros((n_rows, 0, HISTORY + 1, 3))
        self.hw = np.zeros((n_rows, 0, _WLAG + 1, 3))
        self.last_step = np.zeros((n_rows, 0), np.int64)
        self.run = np.zeros((n_rows, 0), np.int64)

    def grow(self, n_new: int, order: npt.NDArray[np.intp]) -> None:
        """Add ``n_new`` ship slots, then reorder the slots by ``order``."""

        def grow(a: npt.NDArray[_G], fill: float) -> npt.NDArray[_G]:
            extra = np.full((a.shape[0], n_new, *a.shape[2:]), fill, a.dtype)
            return np.concatenate([a, extra], axis=1)[:, order]

        self.hy = grow(self.hy, 0.0)
        self.he = grow(self.he, 0.0)
        self.hu = grow(self.hu, 0.0)
        self.hw = grow(self.hw, 0.0)
        self.last_step = grow(self.last_step, -2)
        self.run = grow(self.run, 0)

    def replicate(self, row: int, n: int) -> TrackRings:
        """``n`` copies of row ``row`` (what-if variants of one filter start from its past)."""
        out = TrackRings(n)
        for name in ("hy", "he", "hu", "hw", "last_step", "run"):
            setattr(out, name, np.repeat(getattr(self, name)[row : row + 1], n, axis=0))
        return out

    def reset(self) -> None:
        """Every track starts anew at its next step."""
        self.last_step[:] = -2
        self.run[:] = 0

    def push(
        self,
        row: int,
        idx: npt.NDArray[np.intp],
        k: int,
        y_pred: Array,
        innovation: Array,
        innovation_cov: Array,
        u: Array,
    ) -> Array:
        """Append step ``k`` of row ``row`` for the ships in slots ``idx`` (n,).

        Returns the measurements z = y_pred + innovation (n, 3), heading unwrapped like the
        outputs.
        """
        sel = _as_slice(idx)
        contig = self.last_step[row, sel] == k - 1
        self.run[row, sel] = np.where(contig, self.run[row, sel] + 1, 1)
        self.last_step[row, sel] = k
        for ring in (self.hy, self.he, self.hu, self.hw):
            if isinstance(sel, slice):  # a view: shift in place (numpy buffers the overlap)
                ring[row, sel, :-1] = ring[row, sel, 1:]
            else:
                r = ring[row, idx]
                r[:, :-1] = r[:, 1:]
                ring[row, idx] = r
        y = y_pred.copy()
        prev_psi = self.hy[row, sel, HISTORY - 1, 2]
        y[:, 2] = np.where(contig, prev_psi + wrap_angle(y[:, 2] - prev_psi), y[:, 2])
        self.hy[row, sel, HISTORY] = y
        self.he[row, sel, HISTORY] = innovation
        self.hu[row, sel, HISTORY] = u
        self.hw[row, sel, _WLAG] = whiten(innovation, innovation_cov)
        return y + innovation


class FleetMonitor:
    """Monitoring state of one fleet."""

    def __init__(self, fleet: str, cfg: MonitorConfig, descriptors: list[FilterDescriptor]):
        self.fleet = fleet
        self.cfg = cfg
        self.n_filters = descriptors[0].n_filters
        self.centres = np.zeros((self.n_filters, 2))
        self.spread = float(descriptors[0].cell_spread)
        self.known: set[int] = set()
        self.descriptors: dict[int, FilterDescriptor] = {}
        self.ch = channel_indices(cfg.channels)
        self.bch = channel_indices(cfg.bank_channels)
        # the bank's detection directions: each output's coefficients on its own two past
        # increments (body-frame velocity and its change), see the module docstring
        self._bank_cols = self._bank_columns()
        nl = self.n_filters
        self.ship_ids = np.zeros(0, np.int64)
        self.rings = TrackRings(nl)
        # the last processed step's sample mask (L, ships) and measurements (L, ships, 3)
        self.last_valid = np.zeros((nl, 0), bool)
        self.last_z = np.zeros((nl, 0, 3))
        self.pending: dict[int, dict[int, EstimateArrays]] = {}
        self.last_processed = -1
        self.state: Literal["calibrating", "monitoring"] = "calibrating"
        self.ref_first: int | None = None
        self.ref_steps: tuple[int, int] = (0, 0)
        self._clear_reference()
        self.ref_consistency: dict[int, ConsistencySums] = {}
        self.twins: dict[int, TwinBank] = {}
        # per filter, the last step's twin sensitivities: ship slots (n,) and G (n, 3, P)
        self.last_twin: dict[int, tuple[npt.NDArray[np.intp], Array]] = {}
        self.phys_cal: dict[int, Calibration] = {}
        self.phys_contrast: dict[tuple[int, int | None], ContrastCalibration] = {}
        self.fused: FusedSurrogate | None = None
        self.fused_cal: Calibration | None = None
        self._clear_validation()
        self.bank: dict[int, LocalSurrogate] = {}
        self.bank_cal: dict[int, Calibration] = {}
        self.calibration: CalibrationInfo | None = None
        self.window = WindowSums()  # the block being filled
        self.blocks = self._new_blocks()
        self.windows_done = 0
        self.status: dict[int, FilterStatus] = dict.fromkeys(range(nl), "calibrating")
        self.latest: Diagnosis | None = None
        self.samples_seen = 0
        self.restarts = 0
        #: status changes not yet taken by the caller (see take_events)
        self.events: list[StatusChange] = []
        #: fused position of each ship every TRACK_EVERY steps: (step, time, ship ids, (n, 3))
        self.tracks: deque[tuple[int, float, IntArray, Array]] = deque(maxlen=TRACK_STEPS)
        #: filters whose batches came from far behind (a restart once all of them do)
        self._stale: dict[int, tuple[int, int]] = {}
        #: filters whose batches came from far ahead (a jump once all of them do)
        self._ahead: dict[int, tuple[int, int]] = {}
        #: descriptors a restored calibration was made for (a different one voids it)
        self._calibrated_for: dict[int, dict[str, Any]] = {}
        for d in descriptors:
            self.add_descriptor(d)

    # ---------------------------------------------------------------- bookkeeping
    def add_descriptor(self, d: FilterDescriptor) -> None:
        if d.n_filters != self.n_filters or not 0 <= d.filter_id < self.n_filters:
            raise ValueError(f"descriptor of filter {d.filter_id} disagrees with the grid")
        self.centres[d.filter_id] = d.cell_centre
        self.known.add(d.filter_id)
        self.descriptors[d.filter_id] = d
        saved = self._calibrated_for.get(d.filter_id)
        if saved is not None and saved != _descriptor_key(d):
            log.warning(
                "fleet %s filter %d: descriptor differs from the one of the saved "
                "calibration; calibrating anew",
                self.fleet,
                d.filter_id,
            )
            self.recalibrate()

    def _clear_validation(self) -> None:
        """Forget the fused test's choice of S and its validation (a new calibration)."""
        #: whether the fused tests take each window's own S (target Z, whose residuals are
        #: white: core.lsa.window_own_covariance) rather than the reference's
        self.fused_own_s = False
        #: the fused tests' Cov(X) factor (MonitorConfig.fused_validation_steps); None while
        #: validating
        self.fused_scale: float | None = None
        #: the validation and learning windows' X^T V^-1 X / dof (factor and learned null)
        self.fused_validation = LearnedNull()

    def _clear_reference(self) -> None:
        """Empty the stores of the reference period's rows."""
        self.ref_keep = 1.0  # fraction of the ships whose tracks the reference keeps
        self.ref_seen = 0  # fused samples of the reference period, kept or not
        self.ref_fused = _Store()
        self.ref_bank = {l: _Store() for l in range(self.n_filters)}
        self.ref_phys = {l: _Store() for l in range(self.n_filters)}

    def _new_blocks(self) -> deque[WindowSums]:
        """The ring of stride-long blocks that make up a window (tumbling: one block)."""
        stride = self.cfg.stride or self.cfg.window
        if stride <= 0 or self.cfg.window % stride:
            raise ValueError(f"stride {stride} must divide the window N = {self.cfg.window}")
        return deque(maxlen=self.cfg.window // stride)

    def _bank_columns(self) -> npt.NDArray[np.intp]:
        """The own-increment columns of the bank model for the bank channels."""
        return np.array(
            [i * N_BODY + j for i, c in enumerate(self.bch) for j in (c, 3 + c)], np.intp
        )

    # ---------------------------------------------------------------- life cycle
    def take_events(self) -> list[StatusChange]:
        """The status changes since the last call (the caller publishes and stores them)."""
        out, self.events = self.events, []
        return out

    def _set_status(
        self, new: dict[int, FilterStatus], d: Diagnosis | None = None, summary: str = ""
    ) -> None:
        for l, st in new.items():
            old = self.status.get(l, "calibrating")
            if st != old:
                self.events.append(
                    StatusChange(
                        fleet=self.fleet,
                        filter_id=l,
                        previous=old,
                        status=st,
                        window_index=None if d is None else d.window_index,
                        window_end=None if d is None else d.window_end,
                        raised_by=[]
                        if d is None
                        else [r for r in d.raised_by if r.split(":")[1:2] == [str(l)]],
                        summary=summary if d is None else d.summary,
                    )
                )
        self.status = dict(new)

    def recalibrate(
        self, *, start_step: int | None = None, steps: int | None = None
    ) -> tuple[int, int]:
        """Drop the calibration and calibrate anew on a coming reference period.

        The monitor keeps no raw samples (memory does not grow with N), so the period starts
        at ``start_step`` if given (it must not be in the past) or at the next usable step.

        Parameters
        ----------
        start_step : int, optional
            First step of the reference period [steps].
        steps : int, optional
            Its length [steps]; default: the configured calibration_steps.

        Returns
        -------
        (int, int)
            The first step and the length of the reference period [steps].

        Raises
        ------
        ValueError
            If ``start_step`` lies before the next step to be processed.
        """
        nxt = self.last_processed + 1
        if start_step is not None and start_step < nxt:
            raise ValueError(
                f"start_step {start_step} is in the past: the service keeps no raw samples; "
                f"the next step to be processed is {nxt}"
            )
        self.cfg = dataclasses.replace(
            self.cfg,
            calibration_start=start_step,
            calibration_steps=steps or self.cfg.calibration_steps,
        )
        self.state = "calibrating"
        self.ref_first = None
        self._clear_reference()
        self.ref_consistency = {}
        self.phys_cal, self.bank, self.bank_cal = {}, {}, {}
        self.phys_contrast = {}
        self.fused, self.fused_cal, self.calibration = None, None, None
        self._clear_validation()
        self.window = WindowSums()
        self.blocks = self._new_blocks()
        self._calibrated_for = {}
        self._set_status(
            dict.fromkeys(range(self.n_filters), "calibrating"), summary="recalibration started"
        )
        return (start_step if start_step is not None else nxt, self.cfg.calibration_steps)

    def reconfigure(self, cfg: MonitorConfig) -> bool:
        """Use new options; returns whether they need (and so started) a new calibration.

        alpha and fused_alarm act from the next window; a change of stride restarts the
        window under way; any option of CALIBRATION_FIELDS starts a recalibration.
        """
        old, self.cfg = self.cfg, cfg
        self.ch = channel_indices(cfg.channels)
        self.bch = channel_indices(cfg.bank_channels)
        self._bank_cols = self._bank_columns()
        if old.calibration_key() != cfg.calibration_key():
            self.recalibrate(start_step=None, steps=cfg.calibration_steps)
            return True
        if old.stride != cfg.stride:
            self.window = WindowSums()
            self.blocks = self._new_blocks()
        return False

    def export_state(self) -> bytes:
        """The calibrated models and reference figures, for :meth:`restore_state`.

        A pickle of the monitor's own numpy-array dataclasses; it is written and read only
        by the service itself (the SQLite file is as trusted as the code).
        """
        if self.state != "monitoring":
            raise RuntimeError(f"fleet {self.fleet} is not calibrated")
        return pickle.dumps(
            {
                "format": STATE_FORMAT,
                "config": self.cfg.calibration_key(),
                "descriptors": {l: _descriptor_key(d) for l, d in self.descriptors.items()},
                "fused": self.fused,
                "fused_cal": self.fused_cal,
                "fused_own_s": self.fused_own_s,
                "fused_scale": self.fused_scale,
                "fused_validation": self.fused_validation,
                "bank": self.bank,
                "bank_cal": self.bank_cal,
                "phys_cal": self.phys_cal,
                "phys_contrast": self.phys_contrast,
                "ref_consistency": self.ref_consistency,
                "ref_steps": self.ref_steps,
                "calibration": self.calibration,
            },
            protocol=pickle.HIGHEST_PROTOCOL,
        )

    def restore_state(self, blob: bytes, status: dict[str, FilterStatus] | None = None) -> bool:
        """Monitor with a calibration saved by :meth:`export_state`.

        ``status`` (a saved report's) gives the filters' statuses; default healthy. Returns
        False (and changes nothing) if the state was made with other options or in another
        format; a descriptor that later differs from the saved one starts a recalibration.
        """
        st = pickle.loads(blob)
        if st.get("format") != STATE_FORMAT or st["config"] != self.cfg.calibration_key():
            return False
        for name in (
            "fused",
            "fused_cal",
            "fused_own_s",
            "fused_scale",
            "fused_validation",
            "bank",
            "bank_cal",
            "phys_cal",
            "phys_contrast",
            "ref_consistency",
            "ref_steps",
            "calibration",
        ):
            setattr(self, name, st[name])
        self._calibrated_for = dict(st["descriptors"])
        self.state = "monitoring"
        self._clear_reference()
        restored: dict[int, FilterStatus] = dict.fromkeys(range(self.n_filters), "healthy")
        restored.update({int(k): v for k, v in (status or {}).items() if int(k) in restored})
        self._set_status(restored, summary="calibration restored after a restart")
        for l, d in self.descriptors.items():
            if self._calibrated_for.get(l, _descriptor_key(d)) != _descriptor_key(d):
                self.recalibrate()
                return False
        return True

    def resume(self, latest: Diagnosis) -> None:
        """Continue the window count of a report saved before a restart; it is the latest."""
        self.windows_done = latest.window_index + 1
        self.latest = latest

    def health(self, l: int) -> FilterHealth:
        """Filter l's status and its statistics in the latest window."""
        d = self.latest

        def pick(results: list[FilterTestResult]) -> FilterTestResult | None:
            return next((r for r in results if r.filter_id == l), None)

        return FilterHealth(
            fleet=self.fleet,
            filter_id=l,
            status=self.status[l],
            cell_centre=(float(self.centres[l, 0]), float(self.centres[l, 1])),
            window_index=None if d is None else d.window_index,
            window_end=None if d is None else d.window_end,
            bank=None if d is None else pick(d.bank),
            bank_global=None if d is None else pick(d.bank_global),
            sensitivity=None if d is None else pick(d.sensitivity),
            minmax=None if d is None else pick(d.minmax),
            physical=[] if d is None else [p for p in d.physical if p.filter_id == l],
        )

    def fused_tracks(self, ship: int | None = None) -> dict[int, Array]:
        """Recent fused positions per ship: (n, 4) rows of time [s], x [m], y [m], psi [rad]."""
        if not self.tracks:
            return {}
        ids = np.concatenate([r[2] for r in self.tracks])
        rows = np.concatenate(
            [np.column_stack([np.full(r[2].size, r[1]), r[3]]) for r in self.tracks]
        )
        if ship is not None:
            keep = ids == ship
            ids, rows = ids[keep], rows[keep]
        order = np.argsort(ids, kind="stable")  # by ship, oldest first within each
        ids, rows = ids[order], rows[order]
        cuts = np.flatnonzero(np.diff(ids)) + 1
        return (
            {int(g[0]): r for g, r in zip(np.split(ids, cuts), np.split(rows, cuts), strict=True)}
            if ids.size
            else {}
        )

    def _log_track(self, t: float, k: int) -> None:
        """The fused estimate of every ship some filter reported at step k (from the rings:
        their current outputs, heading unwrapped, which is all one to sin and cos)."""
        have = (self.rings.last_step == k).T  # (ns, L)
        y = self.rings.hy[:, :, HISTORY]  # (L, ns, 3)
        ships = np.nonzero(have.any(axis=1))[0]
        if not ships.size:
            return
        h = have[ships]
        pos = np.einsum("ml,lmc->mc", h, y[:, ships, :2]) / h.sum(axis=1, keepdims=True)
        w = weights(pos, self.centres, self.spread, h)  # (m, L)
        xy = np.einsum("ml,lmc->mc", w, y[:, ships, :2])
        # heading: the weighted mean direction (headings wrap)
        psi = np.arctan2(
            np.einsum("ml,lm->m", w, np.sin(y[:, ships, 2])),
            np.einsum("ml,lm->m", w, np.cos(y[:, ships, 2])),
        )
        self.tracks.append((k, t, self.ship_ids[ships].copy(), np.column_stack([xy, psi])))

    def _slots(self, ids: IntArray) -> npt.NDArray[np.intp]:
        pos = np.searchsorted(self.ship_ids, ids)
        pos_c = np.minimum(pos, max(self.ship_ids.size - 1, 0))
        new = ids[self.ship_ids[pos_c] != ids] if self.ship_ids.size else ids
        if new.size:
            self._grow(np.unique(new))
            pos = np.searchsorted(self.ship_ids, ids)
        return pos.astype(np.intp)

    def _grow(self, new: IntArray) -> None:
        ids = np.concatenate([self.ship_ids, new])
        order = np.argsort(ids, kind="stable").astype(np.intp)
        self.rings.grow(new.size, order)
        self.ship_ids = ids[order]

    # ---------------------------------------------------------------- ingest
    def ingest(self, b: EstimateArrays) -> list[Diagnosis]:
        """Take one batch; return the diagnoses of the windows it closed (see Monitor.ingest)."""
        self._accept(b)
        return self._flush()

    def ingest_many(
        self, batches: list[EstimateArrays]
    ) -> tuple[list[Diagnosis], list[tuple[EstimateArrays, Rejected]]]:
        """Take several batches (a replay) before processing any step.

        Returns the diagnoses and the rejected batches with their reasons: a replay of
        batches that overtook their descriptors fills its steps first, so that none of them
        is late because another filter's batches of the same step were processed already.
        """
        rejected = []
        for b in batches:
            try:
                self._accept(b)
            except Rejected as r:
                rejected.append((b, r))
        return self._flush(), rejected

    def _accept(self, b: EstimateArrays) -> None:
        if b.filter_id not in self.known:
            raise Rejected("unknown_filter", f"no descriptor of {self.fleet}/{b.filter_id} yet")
        if b.step + RESTART_GAP < self.last_processed:
            # a source that restarts sends every filter's steps from the start again; stale
            # or replayed batches must not reset every track (seen in the fuzz test)
            if not _confirmed(self._stale, b, self.n_filters):
                raise Rejected(
                    "stale_step",
                    f"{self.fleet}/{b.filter_id} step {b.step} is {self.last_processed - b.step}"
                    f" steps behind (a restart is taken once every filter sends {CONFIRM_STEPS}"
                    " successive steps of the new count)",
                )
            self._restart(b.step)
        else:
            self._stale.pop(b.filter_id, None)
        ref = self.last_processed if self.last_processed >= 0 else min(self.pending, default=-1)
        if ref >= 0 and b.step > ref + RESTART_GAP:
            # likewise batches far ahead of the stream: one bad sender's step would make
            # every real step late
            if not _confirmed(self._ahead, b, self.n_filters):
                raise Rejected(
                    "future_step",
                    f"{self.fleet}/{b.filter_id} step {b.step} is {b.step - ref} steps ahead "
                    f"(a jump is taken once every filter sends {CONFIRM_STEPS} successive steps)",
                )
        else:
            self._ahead.pop(b.filter_id, None)
        if b.step <= self.last_processed:
            raise Rejected("late_step", f"{self.fleet}/{b.filter_id} step {b.step} came late")
        slot = self.pending.setdefault(b.step, {})
        if b.filter_id in slot:
            raise Rejected("duplicate", f"{self.fleet}/{b.filter_id} step {b.step} twice")
        slot[b.filter_id] = b

    def _flush(self) -> list[Diagnosis]:
        out: list[Diagnosis] = []
        if not self.pending:
            return out
        newest = max(self.pending)
        # while some filter's descriptor is still missing, its batches wait in the bus and
        # come as a replay: hold the steps back (up to DESCRIPTOR_WAIT_STEPS) so that they
        # are not late when they come
        wait = (
            self.cfg.max_delay_steps
            if len(self.known) == self.n_filters
            else max(self.cfg.max_delay_steps, DESCRIPTOR_WAIT_STEPS)
        )
        while self.pending:
            s = min(self.pending)
            if len(self.pending[s]) < self.n_filters and newest - s < wait:
                break
            out.extend(self._process(s, self.pending.pop(s)))
            self.last_processed = s
        return out

    def _restart(self, step: int) -> None:
        """The source restarted its step count (a simulator or fusion centre came back).

        Tracks start anew (their warm-up applies again); the calibration, the window under
        way and the history are kept.
        """
        log.info(
            "fleet %s: steps restarted at %d after %d; tracks reset",
            self.fleet,
            step,
            self.last_processed,
        )
        self.pending.clear()
        self.last_processed = -1
        self.rings.reset()
        self.restarts += 1

    # ---------------------------------------------------------------- one step
    def _process(self, k: int, batches: dict[int, EstimateArrays]) -> list[Diagnosis]:
        nl = self.n_filters
        all_ids = np.unique(np.concatenate([b.ship_ids for b in batches.values()] + [[]]))
        all_ids = all_ids.astype(np.int64)
        self._slots(all_ids)
        ns = self.ship_ids.size
        valid = np.zeros((nl, ns), bool)
        z_cur = np.zeros((nl, ns, 3))
        phys: dict[int, tuple[Array, Array, IntArray]] = {}
        t = None
        for l, b in batches.items():
            t = b.time
            if b.ship_ids.size == 0:
                continue
            idx = self._slots(b.ship_ids)
            if self.cfg.physical:
                phys_rows = self._twin_step(l, b, idx, ns)
                if phys_rows is not None:
                    phys[l] = phys_rows
            z_cur[l, idx] = self.rings.push(
                l, idx, k, b.y_pred, b.innovation, b.innovation_cov, b.u
            )
            valid[l, idx] = (self.rings.run[l, idx] > HISTORY) & (b.track_age >= self.cfg.warmup)
        self.last_valid, self.last_z = valid, z_cur
        if k % TRACK_EVERY == 0 and t is not None:
            self._log_track(float(t), k)
        if valid.any() and t is not None:
            return self._samples(k, float(t), valid, z_cur, phys)
        return []

    def _twin_step(
        self, l: int, b: EstimateArrays, idx: npt.NDArray[np.intp], n_slots: int
    ) -> tuple[Array, Array, IntArray] | None:
        """Step filter l's twins; the score rows (H, sum G^T S^-1 G, ship slots) or None."""
        twins = self.twins.get(l)
        if twins is None:
            d = self.descriptors[l]
            twins = model_kind(d.model_kind).twin_bank(d, PHYSICAL_PARAMETERS)
            if twins is None:  # a kind without twins: no physical test of this filter
                return None
            self.twins[l] = twins
        ok, g, age = twins.step(idx, b.z, b.u, n_slots)
        ok &= (age >= self.cfg.warmup) & (b.track_age >= self.cfg.warmup)
        self.last_twin[l] = (idx[ok], g[ok])
        if not ok.any():
            return None
        h, gram = score(g[ok], b.innovation[ok], b.innovation_cov[ok])
        return h, gram, idx[ok].astype(np.int64)

    def _samples(
        self,
        k: int,
        t: float,
        valid: npt.NDArray[np.bool_],
        z: Array,
        phys: dict[int, tuple[Array, Array, IntArray]],
    ) -> list[Diagnosis]:
        cfg = self.cfg
        ships = np.nonzero(valid.any(axis=0))[0]
        v = valid[:, ships]  # (L, m)
        r = self.rings
        hy, he, hu = r.hy[:, ships], r.he[:, ships], r.hu[:, ships]  # (L, m, 5, 3)
        phi_b, tgt_b = body_regressors(
            hy, he, hu, None if cfg.bank_target == "output" else z[:, ships]
        )  # (L, m, 3, 20), (L, m, 3)
        base_b = np.zeros_like(tgt_b)
        track = (np.arange(self.n_filters)[:, None] * 10_000_019 + ships[None, :]).astype(np.int64)
        self.samples_seen += int(v.sum())
        if self.state == "calibrating":
            if self.ref_first is None:
                if cfg.calibration_start is not None and k < cfg.calibration_start:
                    return []
                self.ref_first = k
                expected = ships.size * cfg.calibration_steps
                self.ref_keep = min(1.0, cfg.reference_samples / max(expected, 1))
            self.ref_seen += ships.size
            keep = kept_ships(self.ship_ids[ships], self.ref_keep)  # (m,) over ``ships``
        # ---- bank rows
        bank_rows = {}
        for l in range(self.n_filters):
            sel = np.nonzero(v[l])[0]
            if sel.size:
                bank_rows[l] = (
                    phi_b[l, sel][:, self.bch],
                    base_b[l, sel][:, self.bch],
                    tgt_b[l, sel][:, self.bch],
                    track[l, sel],
                )
        # ---- consistency sums (reference: for the MSE baseline; windows: the tests)
        lags = np.array(WHITENESS_LAGS)
        run = self.rings.run[:, ships]
        for l in range(self.n_filters):
            sel = np.nonzero(v[l])[0]
            if sel.size:
                hw = self.rings.hw[l, ships[sel]]
                sums = (
                    self.ref_consistency if self.state == "calibrating" else self.window.consistency
                )
                sums.setdefault(l, ConsistencySums()).add(
                    he[l, sel, HISTORY], hw[:, _WLAG], hw[:, _WLAG - lags], run[l, sel, None] > lags
                )
        if not cfg.fused_test:
            if self.state == "calibrating":
                self._add_reference(k, v, hy, keep, bank_rows, phys)
                return []
            self._open_window(t, k).fused_n += ships.size
            return self._add_to_window(bank_rows, phys)
        # ---- fused rows
        rows = fused_rows(
            hy,
            he,
            hu,
            z[:, ships],
            v,
            self.centres,
            self.spread,
            target=cfg.target,
            frame=cfg.frame,
            basis=cfg.ar_basis,
            channels=self.ch,
        )
        phi_f, base_f, w, pos, target_f = rows.phi, rows.base, rows.w, rows.pos, rows.target
        ftrack = ships.astype(np.int64)

        if self.state == "calibrating":
            kf = np.nonzero(keep)[0]
            self.ref_fused.add(
                phi=phi_f[kf],
                base=base_f[kf],
                w=w[kf],
                pos=pos[kf],
                target=target_f[kf],
                track=ftrack[kf],
                step=np.full(kf.size, k, np.int64),
            )
            self._add_reference(k, v, hy, keep, bank_rows, phys)
            return []

        win = self._open_window(t, k)
        assert self.fused is not None
        yts, g = self.fused.gradient(phi_f, base_f, w, pos)
        g2 = g.reshape(-1, g.shape[2])  # (n C, p): the sums as BLAS products
        gf = g2.T @ g2
        if self.fused_own_s:
            hrow = np.matmul((yts - target_f)[:, None, :], g)[:, 0]  # (m, p)
            hf = hrow.sum(axis=0)
            of = hrow.T @ hrow
            win.fused_outer = of if win.fused_outer is None else win.fused_outer + of
        else:
            hf = (yts - target_f).reshape(-1) @ g2
        win.fused_sum = hf if win.fused_sum is None else win.fused_sum + hf
        win.fused_gram = gf if win.fused_gram is None else win.fused_gram + gf
        win.fused_n += g.shape[0]
        return self._add_to_window(bank_rows, phys)

    def _add_reference(
        self,
        k: int,
        v: npt.NDArray[np.bool_],
        hy: Array,
        keep: npt.NDArray[np.bool_],
        bank_rows: dict[int, tuple[Array, Array, Array, IntArray]],
        phys: dict[int, tuple[Array, Array, IntArray]],
    ) -> None:
        """Add step k's bank and physical rows (of the ships ``keep`` marks) to the
        reference; calibrate once the reference period is complete."""
        # the filter's own next output increment (body frame), for the ARMAX cross-check
        own = rotate_to_body(hy[:, :, HISTORY - 1, 2], hy[:, :, HISTORY] - hy[:, :, HISTORY - 1])
        for l, (ph, ba, tg, tr) in bank_rows.items():
            sel = np.nonzero(v[l])[0]
            kb = np.nonzero(keep[sel])[0]
            self.ref_bank[l].add(
                phi=ph[kb],
                base=ba[kb],
                target=tg[kb],
                own=own[l, sel[kb]][:, self.bch],
                track=tr[kb],
                step=np.full(kb.size, k, np.int64),
            )
        for l, (h, gram, slots) in phys.items():  # small (9 parameters): all of it
            self.ref_phys[l].add(
                h=h, gram=gram[None], track=slots, step=np.full(slots.size, k, np.int64)
            )
        assert self.ref_first is not None
        if k - self.ref_first + 1 >= self.cfg.calibration_steps:
            self.ref_steps = (self.ref_first, k)
            self._calibrate()

    def _open_window(self, t: float, k: int) -> WindowSums:
        """The open window (block), with step k at time t [s] as its latest sample."""
        win = self.window
        if win.t_start is None:
            win.t_start = t
        win.t_end, win.step_end = t, k
        return win

    def _add_to_window(
        self,
        bank_rows: dict[int, tuple[Array, Array, Array, IntArray]],
        phys: dict[int, tuple[Array, Array, IntArray]],
    ) -> list[Diagnosis]:
        """Add a step's bank and physical rows to the open window; close it when full."""
        cfg, win = self.cfg, self.window
        for l, (ph, ba, tg, _tr) in bank_rows.items():
            if l in self.bank:
                sur = self.bank[l]
                hb = sur.primary(ph, ba, tg).sum(axis=0)
                gb = sur.gram(ph)
                win.bank_sum[l] = hb + win.bank_sum[l] if l in win.bank_sum else hb
                win.bank_gram[l] = gb + win.bank_gram[l] if l in win.bank_gram else gb
                win.bank_n[l] = win.bank_n.get(l, 0) + ph.shape[0]
        for l, (h, gram, _slots) in phys.items():
            if l in self.phys_cal:
                hs = h.sum(axis=0)
                win.phys_sum[l] = hs + win.phys_sum[l] if l in win.phys_sum else hs
                win.phys_gram[l] = gram + win.phys_gram[l] if l in win.phys_gram else gram
                win.phys_n[l] = win.phys_n.get(l, 0) + h.shape[0]
        if win.fused_n < (cfg.stride or cfg.window):
            return []
        self.blocks.append(win)
        self.window = WindowSums()
        if len(self.blocks) < (self.blocks.maxlen or 1):
            return []
        merged = WindowSums.merged(list(self.blocks), self.windows_done)
        self.windows_done += 1
        d = self.diagnose(merged)
        self._validate(d)
        return [d]

    def _validate(self, d: Diagnosis) -> None:
        """Count a live window towards the fused test's factor: its validation
        (fused_validation_steps), then its learning (fused_learning_steps).

        Windows with an alarm are left out (validation_ratio).
        """
        cfg = self.cfg
        if d.global_ is None or cfg.fused_validation_steps == 0:
            return
        learning = self.fused_scale is not None
        ref_end = self.ref_steps[1]
        ratio = learning_ratio(cfg, d, ref_end) if learning else validation_ratio(d)
        if ratio is not None:
            self.fused_validation = self.fused_validation.add(ratio)
            if learning:
                self.fused_scale = self.fused_validation.factor
        learned = self.fused_validation
        if not learning and learned.count and d.step_end - ref_end >= cfg.fused_validation_steps:
            self.fused_scale = learned.factor
            log.info(
                "fleet %s: fused test validated on %d windows, Cov(X) factor %.3f, "
                "log(t / dof) %.3f +- %.3f",
                self.fleet,
                learned.count,
                self.fused_scale,
                learned.log_mean,
                learned.log_sd,
            )

    # ---------------------------------------------------------------- calibration
    def _calibrate(self) -> None:
        cfg = self.cfg
        # T: the steps a window of N fused samples spans, at the reference's ships per step
        # (all of them: ref_seen counts the samples of the ships the reference left out too)
        n_steps = self.ref_steps[1] - self.ref_steps[0] + 1
        t_win = cfg.window / max(self.ref_seen / n_steps, 1e-9)
        opts: dict[str, Any] = dict(
            lag_depth=cfg.lag_depth, max_lag=cfg.max_lag, window_steps=t_win
        )
        cal_f: Calibration | None = None
        n_ref = self.ref_seen
        if cfg.fused_test:
            rf = self.ref_fused
            phi, base, w, pos, target = (rf.get(k) for k in ("phi", "base", "w", "pos", "target"))
            self.fused = fit_fused(phi, base, w, pos, target, self.centres, self.spread)
            h, gram = self.fused.primary_and_gram(phi, base, w, pos, target)
            self.fused_own_s = cfg.target == "Z"
            del phi, base, w, pos, target
            cal_f = calibrate(h, gram, rf.get("track"), rf.get("step"), **opts)
            n_ref = h.shape[0]
            del h
        self.fused_cal = cal_f
        self.fused_scale = None if cfg.fused_validation_steps > 0 else 1.0
        self.fused_validation = LearnedNull()
        lags: list[int] = []
        reasons: list[str] = []
        for l, st in self.ref_bank.items():
            if st.n == 0:
                lags.append(-1)
                continue
            ph, ba, tg, stp = st.get("phi"), st.get("base"), st.get("target"), st.get("step")
            try:
                sur = fit_local(ph, ba, tg)
                # S from out-of-fold residuals (contiguous fifths of the reference), centred
                # on the full fit's in-sample mean (core.surrogate.cross_fitted_primary)
                fold = ((stp - self.ref_steps[0]) * BANK_FOLDS // n_steps).astype(np.intp)
                cal = calibrate(
                    cross_fitted_primary(sur, ph, ba, tg, fold),
                    sur.gram(ph),
                    st.get("track"),
                    stp,
                    focus=self._bank_cols,
                    samples_per_step=st.n / n_steps,
                    centre=sur.primary(ph, ba, tg).mean(axis=0),
                    **opts,
                )
            except CalibrationError as exc:
                log.warning("fleet %s filter %d: bank not calibrated: %s", self.fleet, l, exc)
                lags.append(-1)
                continue
            self.bank[l] = sur
            self.bank_cal[l] = cal
            lags.append(cal.lag_depth)
            reasons.append(f"filter {l}: {cal.lag_reason}")
        armax = [a for l in sorted(self.bank) if (a := self._armax_check(l)) is not None]
        phys_lags = [-1] * self.n_filters
        for l, st in self.ref_phys.items():
            if st.n == 0:
                continue
            try:
                self.phys_cal[l] = calibrate(
                    st.get("h"),
                    st.get("gram").sum(axis=0),
                    st.get("track"),
                    st.get("step"),
                    samples_per_step=st.n / n_steps,
                    **opts,
                )
                phys_lags[l] = self.phys_cal[l].lag_depth
            except CalibrationError as exc:
                log.warning(
                    "fleet %s filter %d: physical test not calibrated: %s", self.fleet, l, exc
                )
        self.phys_contrast = self._contrast_calibration(opts)
        self.calibration = CalibrationInfo(
            reference_steps=self.ref_steps,
            n_samples=int(n_ref),
            p_fused=0 if cal_f is None else cal_f.p,
            p_bank=N_BODY * len(self.bch),
            lag_depth_fused=-1 if cal_f is None else cal_f.lag_depth,
            lag_depth_bank=lags,
            lag_depth_physical=phys_lags,
            lag_reason="fused test off" if cal_f is None else cal_f.lag_reason,
            lag_reason_bank=reasons,
            window_steps=float(t_win),
            armax=armax,
            target=cfg.target,
            channels=list(cfg.channels),
            ar_basis=cfg.ar_basis,
        )
        self._clear_reference()
        self.state = "monitoring"
        self._calibrated_for = {l: _descriptor_key(d) for l, d in self.descriptors.items()}
        self._set_status(
            dict.fromkeys(range(self.n_filters), "healthy"),
            summary=f"calibrated on steps {self.ref_steps[0]}-{self.ref_steps[1]}",
        )
        log.info(
            "fleet %s calibrated on steps %s: fused p=%d, I=%d (%s)",
            self.fleet,
            self.ref_steps,
            self.calibration.p_fused,
            self.calibration.lag_depth_fused,
            self.calibration.lag_reason,
        )

    def _contrast_calibration(
        self, opts: dict[str, Any]
    ) -> dict[tuple[int, int | None], ContrastCalibration]:
        """The cross-filter contrasts of the physical test (fdi_service.core.contrast), or
        none where fewer than three filters share (90 % of) their reference rows."""
        ls = sorted(self.phys_cal)
        if len(ls) < 3:
            return {}
        stores = [self.ref_phys[l] for l in ls]
        width = int(max(int(st.get("track").max()) for st in stores)) + 1
        keys = [st.get("step") * width + st.get("track") for st in stores]
        common, index = common_rows(keys)
        if common.size < 0.9 * max(k.size for k in keys):
            log.info(
                "fleet %s: physical test on the filters' own scores: they share %d of %d "
                "reference rows (contrasts need 90 %%)",
                self.fleet,
                common.size,
                max(k.size for k in keys),
            )
            return {}
        h = [stores[i].get("h")[index[i]] - self.phys_cal[l].h_mean for i, l in enumerate(ls)]
        track, step = common % width, common // width
        # Bartlett lags of the contrasts: a twentieth of the reference (1500 steps: 75), where
        # the estimate's sd is ~6 % of the lag-0 variance (core.lsa.calibrate_window_lags)
        n_steps = self.ref_steps[1] - self.ref_steps[0] + 1
        max_lag = max(n_steps // 20, 1)
        pos = {l: i for i, l in enumerate(ls)}
        cov = filter_covariances(h, track, step, opts["window_steps"])
        out: dict[tuple[int, int | None], ContrastCalibration] = {}
        try:
            for l, excluded, ctrl in contrast_sets(ls):
                beta = control_weights(cov, pos[l], [pos[c] for c in ctrl])
                rows = contrast(h[pos[l]], np.stack([h[pos[c]] for c in ctrl]), beta)
                cal = calibrate_window_lags(
                    rows,
                    self.phys_cal[l].m * common.size,
                    track,
                    step,
                    max_lag=max_lag,
                    samples_per_step=common.size / n_steps,
                )
                out[l, excluded] = ContrastCalibration(tuple(ctrl), beta, cal)
        except CalibrationError as exc:
            log.warning("fleet %s: physical test on the filters' own scores: %s", self.fleet, exc)
            return {}
        return out

    def _armax_check(self, l: int) -> ArmaxCheck | None:
        """Filter l's exact ARMAX form (descriptor) beside its fitted bank model."""
        d = self.descriptors.get(l)
        if d is None or self.bch != [0, 1, 2]:
            return None
        st = self.ref_bank[l]
        phi = st.get("phi")
        u0 = float(np.median(phi[:, 0, 0])) / d.ts
        try:
            lin = model_kind(d.model_kind).linearised(d, u0)
            if lin is None:
                return None
            gain = steady_state_gain(lin.a, lin.c, lin.q, lin.r)
            form = exact_armax(lin.a, lin.b, lin.c, gain)
            # the own-output model: noise-free targets identify the Markov parameters
            theta = fit_local(phi, st.get("base"), st.get("own")).theta
        except (ValueError, np.linalg.LinAlgError, CalibrationError) as exc:
            log.warning("fleet %s filter %d: no ARMAX cross-check: %s", self.fleet, l, exc)
            return None
        # theta (3, 28): rows the outputs; columns 6:9 multiply u(k-1), 12:15 eps(k-1)
        exact_u, fit_u = np.diag(form.input_gain), np.diag(theta[:, 6:9])
        exact_e, fit_e = np.diag(form.innovation_gain), np.diag(theta[:, 12:15])
        # the flag uses the innovation gains: the input gains are poorly identified (inputs
        # vary slowly, u(k-1) and u(k-2) are nearly collinear) and are only reported
        dis = float(np.max(np.abs(fit_e - exact_e) / np.abs(exact_e)))
        return ArmaxCheck(
            filter_id=l,
            surge_speed=u0,
            denominator=form.den.tolist(),
            exact_input_gain=exact_u.tolist(),
            fitted_input_gain=fit_u.tolist(),
            exact_innovation_gain=exact_e.tolist(),
            fitted_innovation_gain=fit_e.tolist(),
            disagreement=dis,
            agrees=dis <= ARMAX_TOLERANCE,
        )

    # ---------------------------------------------------------------- a window's tests
    def diagnose(self, win: WindowSums) -> Diagnosis:
        """The tests and the decision of one window's sums (also the latest diagnosis)."""
        cfg = self.cfg
        nl = self.n_filters
        # the alarm families share alpha (Bonferroni): the bank, the physical-parameter test
        # when on, the fused global test when it joins (fused_alarm)
        n_fam = 1 + int(cfg.physical) + int(cfg.fused_alarm)
        a_fam = cfg.alpha / n_fam
        a_det = a_fam / nl
        a_iso = cfg.alpha / nl
        g: ChiSquareResult | None = None
        sens: list[FilterTestResult] = []
        mm: list[FilterTestResult] = []
        fused_joins = cfg.fused_alarm and self.fused_scale is not None
        rules: list[int] = []
        ratio: float | None = None
        null: Literal["chi2", "empirical"] | None = None
        if self.fused_cal is not None and self.fused is not None:
            assert win.fused_sum is not None and win.fused_gram is not None
            s_w = (
                None
                if win.fused_outer is None
                else window_own_covariance(win.fused_outer, win.fused_sum, win.fused_n)
            )
            x, fused_tests = LocalTests.for_window(
                self.fused_cal,
                win.fused_sum,
                win.fused_gram,
                win.fused_n,
                s_window=s_w,
                scale=self.fused_scale or 1.0,
            )
            shares = information_shares(
                fused_tests.m,
                self.fused_cal.m,
                [self.fused.consequent_columns(l) for l in range(nl)],
            )
            rules = [l for l in range(nl) if shares[l] >= cfg.fused_min_rule_share]
            if not rules:
                rules = [int(np.argmax(shares))]
            cols_of = {l: self.fused.rule_columns(l) for l in rules}
            keep = np.sort(np.concatenate(list(cols_of.values())))
            tests = fused_tests.restricted(keep)
            xk = x[keep]
            g = tests.global_test(xk, a_fam if cfg.fused_alarm else a_det)
            ratio = g.statistic * tests.scale / max(g.dof, 1)
            null = "chi2"
            learned = self.fused_validation
            if (
                cfg.fused_null == "empirical"
                and self.fused_scale is not None
                and learned.ready
                and ratio > 0
            ):
                stat = learned.chi2_equivalent(ratio, g.dof, cfg.fused_null_dof)
                g = chi2_result(stat, g.dof, g.alpha)
                null = "empirical"
            for l in rules:
                cols = np.searchsorted(keep, cols_of[l])
                sens.append(_filter_result(tests.sensitivity_test(xk, cols, a_iso), l))
                mm.append(_filter_result(tests.minmax_test(xk, cols, a_iso), l))
        bank: list[FilterTestResult] = []
        bank_global: list[FilterTestResult] = []
        for l in range(nl):
            if l in self.bank_cal and win.bank_n.get(l, 0) > 0:
                xb, bt = LocalTests.for_window(
                    self.bank_cal[l], win.bank_sum[l], win.bank_gram[l], win.bank_n[l]
                )
                bank.append(_filter_result(bt.marginal_test(xb, self._bank_cols, a_det), l))
                bank_global.append(_filter_result(bt.global_test(xb, a_det), l))
        physical = self._physical(win, a_fam)

        # evidence: every fired test of the alarm families, ranked by its Bonferroni-adjusted
        # p-value p alpha / alpha_test (log, so that p-values that underflow still rank)
        evidence: list[tuple[float, int, str]] = [
            (_log_pvalue(r) - np.log(r.alpha / cfg.alpha), r.filter_id, f"bank:{r.filter_id}")
            for r in bank
            if r.exceeded
        ]
        if cfg.physical:
            evidence += [
                (
                    _log_pvalue(r) - np.log(r.alpha / cfg.alpha),
                    r.filter_id,
                    f"physical:{r.filter_id}:{r.param}",
                )
                for r in physical
                if r.exceeded
            ]
        evidence.sort()
        isolated = list(dict.fromkeys(l for _, l, _ in evidence))
        fused_raised = g is not None and g.exceeded and fused_joins
        raised = (["global"] if fused_raised else []) + [e for *_, e in evidence]
        alarm = bool(raised)
        if alarm and not isolated:
            for family, results in (("minmax", mm), ("sensitivity", sens)):
                fired = sorted((r for r in results if r.exceeded), key=_log_pvalue)
                isolated = [r.filter_id for r in fired]
                if isolated:
                    raised += [f"{family}:{l}" for l in isolated]
                    break
        new_status: dict[int, FilterStatus] = {
            l: ("faulty" if l in isolated else "healthy") for l in range(nl)
        }
        if not alarm:
            summary = "no fault detected" + _detectability(physical)
        elif isolated:
            summary = f"fault detected by {', '.join(raised)}; isolated filter(s) " + ", ".join(
                map(str, isolated)
            )
        else:
            summary = "fault detected by the fused global test; no filter isolated"
        for l in isolated:
            fired_p = [p for p in physical if p.filter_id == l and p.exceeded]
            if fired_p:
                best = max(fired_p, key=lambda p: p.statistic)
                summary += (
                    f"; filter {l}: {best.param} off by {100 * best.delta:+.2f} % "
                    f"(±{100 * best.delta_ci:.2f} %)"
                )
        d = Diagnosis(
            fleet=self.fleet,
            window_index=win.index,
            window_start=float(win.t_start or 0.0),
            window_end=float(win.t_end),
            step_end=int(win.step_end),
            n_samples=int(win.fused_n),
            alarm=alarm,
            global_=None if g is None else _result(g),
            fused_scale=self.fused_scale if g is not None else None,
            fused_ratio=ratio,
            fused_null=null,
            fused_rules=rules,
            isolated=isolated,
            raised_by=raised,
            bank=bank,
            bank_global=bank_global,
            sensitivity=sens,
            minmax=mm,
            consistency=self._consistency(win),
            physical=physical,
            status={str(k): v for k, v in new_status.items()},
            summary=summary,
        )
        self._set_status(new_status, d)
        self.latest = d
        return d

    def _physical(self, win: WindowSums, a_fam: float) -> list[PhysicalTestResult]:
        """Per (filter, parameter) 1-dof tests, their levels, estimates and detectability.

        Each filter's score is tested against the same parameter's scores of the filters
        that share its ships (a cross-filter contrast, fdi_service.core.contrast) where the
        calibration has them and ``physical_contrast`` is on, else on its own. Isolation is
        step-down: once the most significant filter is found, the others are re-tested with
        it removed from their controls, so its fault does not drag healthy filters along;
        if another filter still fires then, more than one filter is off, and the window is
        tested on the filters' own scores (two faulty controls drag a healthy filter's
        contrast as far as a faulty filter's own).

        The tests share ``a_fam``: uniformly (a_fam / (L P)) or, with ``physical_levels``
        "power", by the weighted Bonferroni levels of :func:`core.allocation.power_levels`
        at the shifts sqrt(N) |M_jj| delta* / sqrt(V_jj) that a change delta* =
        ``physical_design`` of each parameter would cause in this window. Those depend on
        the window's sensitivities and the reference's S (the traffic), not on the tested
        innovations, so the family-wise level holds given the traffic.
        """
        ls = sorted(win.phys_n)
        if not ls:
            return []
        first = {l: self._physical_statistics(win, l, None) for l in ls}
        if self.cfg.physical_levels == "power":
            mu = np.concatenate(
                [
                    np.sqrt(n) * np.abs(m_jj) * self.cfg.physical_design / sd
                    for n, _, sd, m_jj, _ in first.values()
                ]
            )
            cuts = np.cumsum([v[1].size for v in first.values()])[:-1]
            levels = dict(zip(ls, np.split(power_levels(mu, a_fam), cuts), strict=True))
        else:
            n_tests = sum(v[1].size for v in first.values())
            levels = {l: np.full(v[1].size, a_fam / n_tests) for l, v in first.items()}
        final = dict(first)
        # step-down: the most significant fired test's filter, then the others without it
        fired = _fired(first, levels)
        if fired and any(first[l][4] for l in ls):
            top = min(fired)[1]
            for l in ls:
                if l != top and (l, top) in self.phys_contrast:
                    final[l] = self._physical_statistics(win, l, top)
            if _fired({l: v for l, v in final.items() if l != top}, levels):
                # another filter still fires without the first: more than one filter is off
                # (two faulty controls drag a healthy filter's contrast as far as a faulty
                # one's), so this window is tested on the filters' own scores. Only windows
                # whose contrasts fired get here: the family-wise level is unchanged.
                final = {l: self._physical_statistics(win, l, None, own=True) for l in ls}
        out = []
        for l in ls:
            n, x, sd, m_jj, controls = final[l]
            alpha = levels[l]
            # marginal 1-dof score tests, one parameter changed at a time (the single-fault
            # hypothesis): t_j = X_j^2 / V_jj; X_j ~ N(sqrt(N) M_jj delta_j, V_jj)
            t = (x / sd) ** 2
            delta = x / (np.sqrt(n) * m_jj)
            ci = 1.96 * sd / (np.sqrt(n) * np.abs(m_jj))
            # power 0.9: sqrt(lambda) = sqrt(threshold) + z_0.9, lambda = N delta^2 M_jj^2 / V_jj
            thr = special.chdtri(1, alpha)
            detectable = (np.sqrt(thr) + _Z90) * sd / (np.sqrt(n) * np.abs(m_jj))
            for j, name in enumerate(self.twins[l].params):
                r = chi2_result(float(t[j]), 1, float(alpha[j]))
                out.append(
                    PhysicalTestResult.model_validate(
                        {
                            **_fields(r),
                            "filter_id": l,
                            "param": name,
                            "delta": float(delta[j]),
                            "delta_ci": float(ci[j]),
                            "detectable": float(detectable[j]),
                            "controls": list(controls),
                        }
                    )
                )
        return out

    def _physical_statistics(
        self, win: WindowSums, l: int, excluded: int | None, *, own: bool = False
    ) -> tuple[int, Array, Array, Array, tuple[int, ...]]:
        """Filter l's physical X, sqrt(diag V), diag M_w and controls in this window.

        With a contrast calibration for (l, excluded) whose controls all have about the
        same samples in the window (within 5 %), X is the contrast's; else (or ``own``)
        l's own score.
        """
        n = win.phys_n[l]
        use = self.cfg.physical_contrast and not own
        cc = self.phys_contrast.get((l, excluded)) if use else None
        if cc is not None and all(abs(win.phys_n.get(c, 0) - n) <= 0.05 * n for c in cc.controls):

            def centred(k: int) -> Array:
                return win.phys_sum[k] - win.phys_n[k] * self.phys_cal[k].h_mean

            total = contrast(centred(l), np.stack([centred(c) for c in cc.controls]), cc.beta)
            x, v, m_w = window_statistics(cc.cal, total, win.phys_gram[l], n)
            return n, x, np.sqrt(np.diag(v)), np.diag(m_w), cc.controls
        x, v, m_w = window_statistics(self.phys_cal[l], win.phys_sum[l], win.phys_gram[l], n)
        return n, x, np.sqrt(np.diag(v)), np.diag(m_w), ()

    def _consistency(self, win: WindowSums) -> list[ConsistencyReport]:
        out = []
        for l, sums in sorted(win.consistency.items()):
            r = consistency_tests(sums, self.cfg.alpha, self.ref_consistency.get(l))
            out.append(
                ConsistencyReport(
                    filter_id=l,
                    n_samples=sums.n,
                    nis_mean=r.nis_mean,
                    nis_bounds=r.nis_bounds,
                    nis_p_value=r.nis_pvalue,
                    whiteness=_result(chi2_result(r.whiteness, r.whiteness_dof, self.cfg.alpha)),
                    nme=_result(chi2_result(r.nme, 3, self.cfg.alpha)),
                    mse=r.mse,
                    mse_reference=r.mse_reference,
                    mse_ratio=r.mse_ratio,
                    mse_threshold=r.mse_threshold,
                    mse_p_value=r.mse_pvalue,
                    failed=r.failed,
                )
            )
        return out


def _fired(
    stats: dict[int, tuple[int, Array, Array, Array, tuple[int, ...]]], levels: dict[int, Array]
) -> list[tuple[float, int]]:
    """(log of p / level, filter) of the filters whose most significant physical test fired."""
    out = []
    for l, (_, x, sd, _, _) in stats.items():
        adj = special.log_ndtr(-np.abs(x / sd)) + np.log(2) - np.log(levels[l])
        if adj.min() < 0:
            out.append((float(adj.min()), l))
    return out


def _confirmed(seen: dict[int, tuple[int, int]], b: EstimateArrays, n_filters: int) -> bool:
    """Record ``b`` as evidence of a new step count; True (and forget the evidence) once every
    filter has sent CONFIRM_STEPS successive steps of it, within RESTART_GAP of each other."""
    last, run = seen.get(b.filter_id, (-10, 0))
    seen[b.filter_id] = (b.step, run + 1 if b.step == last + 1 else 1)
    steps = [s for s, _ in seen.values()]
    ok = (
        len(seen) == n_filters
        and all(r >= CONFIRM_STEPS for _, r in seen.values())
        and max(steps) - min(steps) <= RESTART_GAP
    )
    if ok:
        seen.clear()
    return ok


def _descriptor_key(d: FilterDescriptor) -> dict[str, Any]:
    """A descriptor as the plain data a saved calibration is compared with."""
    return d.model_dump()


def _detectability(physical: list[PhysicalTestResult]) -> str:
    """What this window could have revealed: per parameter the smallest change (best filter)."""
    best: dict[str, float] = {}
    for p in physical:
        best[p.param] = min(best.get(p.param, np.inf), p.detectable)
    if not best:
        return ""
    ranked = sorted(best.items(), key=lambda kv: kv[1])
    seen = ", ".join(f"{k} {100 * v:.2g} %" for k, v in ranked if v <= BLIND_CHANGE)
    blind = [k for k, v in best.items() if v > BLIND_CHANGE]
    text = f"; this window detects (90 %) changes of at least {seen}" if seen else ""
    if blind:
        text += f"; this traffic cannot reveal changes of {', '.join(sorted(blind))} under 5 %"
    return text


class Monitor:
    """All fleets. Fleets start when the descriptors of their filters are known."""

    def __init__(self, cfg: MonitorConfig | None = None) -> None:
        self.cfg = cfg or MonitorConfig()
        self.fleets: dict[str, FleetMonitor] = {}

    def add_descriptor(self, d: FilterDescriptor) -> None:
        if d.fleet in self.fleets:
            self.fleets[d.fleet].add_descriptor(d)
        else:
            self.fleets[d.fleet] = FleetMonitor(d.fleet, self.cfg, [d])

    def ingest(self, b: EstimateArrays) -> list[Diagnosis]:
        """Take one batch; return the diagnoses of the windows it closed.

        Raises
        ------
        Rejected
            With reason ``unknown_fleet``, ``unknown_filter``, ``late_step`` or ``duplicate``.
        """
        fm = self.fleets.get(b.fleet)
        if fm is None:
            raise Rejected("unknown_fleet", f"no descriptor of fleet {b.fleet!r} yet")
        return fm.ingest(b)

    def ingest_many(
        self, batches: list[EstimateArrays]
    ) -> tuple[list[Diagnosis], list[tuple[EstimateArrays, Rejected]]]:
        """Several batches (a replay), per fleet all accepted before any step is processed;
        returns the diagnoses and the rejected batches with their reasons."""
        out: list[Diagnosis] = []
        rejected: list[tuple[EstimateArrays, Rejected]] = []
        by_fleet: dict[str, list[EstimateArrays]] = defaultdict(list)
        for b in batches:
            if b.fleet in self.fleets:
                by_fleet[b.fleet].append(b)
            else:
                rejected.append((b, Rejected("unknown_fleet", f"no descriptor of {b.fleet!r}")))
        for fleet, bs in by_fleet.items():
            d, r = self.fleets[fleet].ingest_many(bs)
            out += d
            rejected += r
        return out, rejected
