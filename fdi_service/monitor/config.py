"""The method's options (:class:`MonitorConfig`), each written once with :func:`option`.

``Settings``, the ``fdi-service`` flags and the body of ``PUT /fleets/{fleet}/config`` are
derived from these fields (:mod:`fdi_service.options`). Why each default is what it is, with
the figures that chose it, is in the documentation's method and benchmark pages.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

from ..core.surrogate import channel_indices
from ..options import check_bounds, option

__all__ = ["CALIBRATION_FIELDS", "CYCLE_SCALED", "MonitorConfig", "parse_channels"]


def parse_channels(text: str) -> tuple[str, ...]:
    """'x,y' -> ('x', 'y'); ValueError names an unknown channel."""
    names = tuple(c.strip() for c in text.split(",") if c.strip())
    channel_indices(names)
    return names


#: options that shape the calibrated models: changing one needs a new calibration
CALIBRATION_FIELDS = (
    "window",
    "target",
    "channels",
    "bank_target",
    "bank_channels",
    "bank_clip",
    "traffic_variance",
    "ar_basis",
    "frame",
    "lag_depth",
    "max_lag",
    "physical",
    "tuning",
    "sensor_test",
    "fused_test",
    "fused_validation_steps",
    "fused_learning_steps",
    "fused_min_rule_share",
)


#: step-valued options whose defaults follow a filter's cycle (MonitorConfig.for_cycle), with
#: their floors [steps]
CYCLE_SCALED = {
    "warmup": 10,
    "calibration_steps": 100,
    "fused_validation_steps": 100,
    "fused_learning_steps": 400,
}


@dataclass(frozen=True)
class MonitorConfig:
    """Options of the method, by family: the window and reference (``window``), the fused
    TS-ARMAX tests of Eqs. 10.200-10.212 (``fused``), the per-filter bank (``bank``) and the
    physical-parameter test (``physical``). Each field's help says what it does; the
    documentation's method page says why.

    Raises
    ------
    ValueError
        Naming the option, if one is out of its bounds or the options contradict each other.
    """

    # ---- window and reference
    alpha: float = option(
        0.01,
        "family-wise significance of the alarm",
        unit="-",
        gt=0,
        lt=0.5,
        family="window",
        live=True,
    )
    window: int = option(
        2000,
        "N, samples pooled over ships per test window",
        unit="samples",
        ge=50,
        le=1_000_000,
        family="window",
        live=True,
    )
    stride: int | None = option(
        None,
        "samples between window ends, a divisor of N (default: tumbling windows)",
        unit="samples",
        ge=1,
        le=1_000_000,
        family="window",
        live=True,
    )
    calibration_steps: int = option(
        1500,
        "length of the fault-free reference period (at a 1 s cycle; follows longer cycles)",
        unit="steps",
        ge=50,
        family="window",
    )
    calibration_start: int | None = option(
        None,
        "first step of the reference period (default: the first usable step)",
        unit="steps",
        ge=0,
        family="window",
    )
    descriptor_confirm_steps: int = option(
        100,
        "a changed descriptor of a calibrated filter is held until its source puts it again "
        "this many steps later (or a recalibration is asked for)",
        unit="steps",
        ge=0,
        family="window",
    )
    source_takeover_steps: int = option(
        20,
        "a second publisher of a filter's batches (another source id) is dropped as "
        "other_source; it takes the filter over only after this many of its steps with none "
        "from the first (a publisher that restarted)",
        unit="steps",
        ge=1,
        family="window",
    )
    warmup: int = option(
        300,
        "track age before a track's samples count (at a 1 s cycle; follows longer cycles)",
        unit="steps",
        ge=0,
        family="window",
    )
    lag_depth: int | None = option(
        None,
        "fixed lag depth I of Eq. 10.199 (default: chosen from the data)",
        unit="lags",
        ge=0,
        le=1000,
        family="window",
        live=True,
    )
    max_lag: int = option(
        200, "largest data-chosen lag depth I", unit="lags", ge=1, family="window", flag=False
    )
    max_delay_steps: int = option(
        3,
        "how far a step may lag behind the newest before it is processed",
        unit="steps",
        ge=0,
        family="window",
        flag=False,
    )
    reference_samples: int = option(
        40_000,
        "most fused samples the reference keeps (a larger fleet keeps a fixed subset "
        "of its ships' whole tracks)",
        unit="samples",
        ge=1_000,
        family="window",
    )
    # ---- fused TS-ARMAX tests
    fused_test: bool = option(
        True,
        "the fused TS-ARMAX model and its global, sensitivity and min-max tests "
        "(O(L^2) per sample; off for large grids)",
        family="fused",
    )
    target: Literal["F", "Z"] = option(
        "Z",
        "residual target of the fused test: F the fused output, Z the measurement",
        family="fused",
        live=True,
    )
    channels: tuple[str, ...] = option(
        ("x", "y", "psi"),
        "output channels of the fused test, e.g. x,y",
        family="fused",
        live=True,
        parse=parse_channels,
    )
    ar_basis: Literal["increments", "levels"] = option(
        "increments",
        "AR basis of the fused model (levels only with --frame earth)",
        family="fused",
    )
    frame: Literal["body", "earth"] = option(
        "body",
        "frame of the fused model's regressors: body (each ship's fuzzy-weighted "
        "heading) or earth (the chapter's)",
        family="fused",
    )
    fused_alarm: bool = option(
        False,
        "let the fused global test raise alarms (off: reported only)",
        family="fused",
        live=True,
    )
    fused_validation_steps: int = option(
        2000,
        "validation period after the reference whose fault-free windows measure the "
        "fused test's variance factor (0: none)",
        unit="steps",
        ge=0,
        family="fused",
    )
    fused_learning_steps: int = option(
        8000,
        "steps after the reference whose alarm-free windows keep refining the fused "
        "test's factor and null",
        unit="steps",
        ge=0,
        family="fused",
    )
    fused_min_rule_share: float = option(
        0.1,
        "least share of the reference's information on a rule for a window's fused "
        "tests to cover it (0: every rule)",
        unit="-",
        ge=0,
        lt=1,
        family="fused",
    )
    fused_null: Literal["chi2", "empirical"] = option(
        "empirical",
        "null of the fused global test once validated: chi2 (t / factor) or "
        "empirical (learned from the validation and learning windows)",
        family="fused",
        live=True,
    )
    fused_null_dof: float = option(
        6.0,
        "cap on the dof of the empirical null's Student t",
        unit="-",
        ge=1,
        le=1e6,
        family="fused",
        live=True,
    )
    # ---- per-filter bank
    bank_target: Literal["output", "measurement"] = option(
        "measurement",
        "bank residual target: the filter's own next measurement or output",
        family="bank",
    )
    bank_channels: tuple[str, ...] = option(
        ("x", "y", "psi"),
        "outputs of the bank tests (surge, sway, yaw as x, y, psi)",
        family="bank",
        live=True,
        parse=parse_channels,
    )
    bank_clip: float | None = option(
        None,
        "bounded influence: each sample's bank score is shrunk to this quantile of the "
        "reference scores' norms (1: off; default 0.99 for kinematic and linear trackers, "
        "whose real traffic is heavy-tailed, off for the ship models)",
        unit="-",
        gt=0.5,
        le=1.0,
        family="bank",
    )
    bank_track_clip: float | None = option(
        None,
        "bounded influence per ship: each ship's sum of bank scores in a window is shrunk "
        "to this chi-square quantile of its own length (1: off; default 0.999 for kinematic "
        "and linear trackers, off for the ship models)",
        unit="-",
        gt=0.5,
        le=1.0,
        family="bank",
    )
    traffic_variance: Literal["auto", "on", "off"] = option(
        "auto",
        "the bank test's variance follows each window's track lengths, from how much the "
        "reference's tracks differ in their own means (core.lsa.between_tracks; auto: on "
        "for kinematic and linear trackers of recorded traffic, off for the ship models)",
        family="bank",
    )
    # ---- tuning test
    tuning: Literal["auto", "on", "off"] = option(
        "auto",
        "run the tuning test (each filter's innovation size against its S and their lag-1 "
        "correlation, against the reference; joins the alarm family). auto: on in fleets "
        "with kinematic or linear trackers, off for the ship models",
        family="tuning",
    )
    sensor_test: Literal["auto", "on", "off"] = option(
        "auto",
        "run the sensor test (each filter's reports against the other filters' of the "
        "ships they share: a sensor's position bias or latency; joins the alarm family). "
        "auto: on in fleets with kinematic or linear trackers, off for the ship models",
        family="tuning",
    )
    # ---- physical-parameter test
    physical: bool = option(
        False,
        "run the physical-parameter test (twins of every filter; joins the alarm family)",
        family="physical",
    )
    physical_levels: Literal["power", "uniform"] = option(
        "power",
        "split of the physical test's alpha: power (weighted Bonferroni, where the "
        "window can see a change of physical_design) or uniform; the tuning and sensor "
        "tests split theirs over the filters alike (their designs: Q or R x2, a bias of "
        "one sigma_R, a latency of one cycle)",
        family="physical",
    )
    physical_design: float = option(
        0.005,
        "relative change the power levels are tuned for",
        unit="-",
        gt=0,
        lt=1,
        family="physical",
    )
    physical_contrast: bool = option(
        True,
        "test each filter's physical score against the filters that share its ships "
        "(cross-filter contrasts)",
        family="physical",
    )

    def __post_init__(self) -> None:
        check_bounds(self)
        channel_indices(self.channels)
        channel_indices(self.bank_channels)
        if self.ar_basis == "levels" and self.frame != "earth":
            raise ValueError("ar_basis: levels needs frame earth")
        stride = self.stride or self.window
        if self.window % stride:
            raise ValueError(f"stride: {stride} must divide the window N = {self.window}")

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

    def for_cycle(self, ts: float) -> MonitorConfig:
        """The options for filters of cycle ``ts`` [s] (CYCLE_SCALED).

        The step-valued defaults were chosen at the simulator's 1 s cycle. At a longer cycle a
        value left at its default is scaled to the same time span, with a floor in steps
        (warm-up 10 cycles: a Kalman gain settles in some updates; reference 100 cycles;
        validation 100 and learning 400): at an AIS tracker's 10 s cycle the warm-up is 30
        cycles (5 min) and the reference 150 (25 min), at 60 s 10 and 100. A value set to
        anything else is kept as given; at a cycle of 1 s or less nothing changes.
        """
        if not ts > 1.0:
            return self
        defaults: dict[str, Any] = {f.name: f.default for f in dataclasses.fields(self)}
        changes: dict[str, Any] = {
            name: max(floor, round(int(defaults[name]) / ts))
            for name, floor in CYCLE_SCALED.items()
            if getattr(self, name) == defaults[name]
        }
        return dataclasses.replace(self, **changes) if changes else self

    def calibration_key(self) -> dict[str, Any]:
        """The options a calibration depends on (CALIBRATION_FIELDS)."""
        d = self.as_dict()
        return {k: d[k] for k in CALIBRATION_FIELDS}
