"""The fused TS-ARMAX tests (section 10.5): global (Eq. 10.200), sensitivity (Eq. 10.203) and
min-max (Eq. 10.212), with the validated variance factor and the learned null.

The model is fitted on the reference (:func:`fdi_service.core.surrogate.fit_fused`). With
target Z the window's own S is used (:func:`fdi_service.core.lsa.window_own_covariance`).
After the validation period (``fused_validation_steps``) the statistics are divided by the
factor measured on its fault-free windows, refined until ``fused_learning_steps``; until
then the fused test raises no alarm. With ``fused_null`` "empirical" the global test's
p-value comes from the same windows' learned null (:class:`fdi_service.core.null.LearnedNull`).
A window's tests cover the rules it informs (``fused_min_rule_share``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from ...core.blocks import RuleLayout, compact_gram, compact_sum
from ...core.lsa import (
    Calibration,
    ChiSquareResult,
    LocalTests,
    calibrate,
    chi2_result,
    information_shares,
    window_own_covariance,
)
from ...core.null import LearnedNull
from ...core.surrogate import (
    CHANNELS,
    CONSEQUENTS,
    FusedRows,
    FusedSurrogate,
    channel_indices,
    fit_fused,
    fused_rows,
)
from ...schema import Diagnosis, FilterTestResult
from ..config import MonitorConfig
from ..reference import ReferenceBuffer
from ..results import filter_result
from ..rows import StepRows
from ..sums import WindowSums
from . import CalibrationContext

__all__ = ["FusedFamily", "FusedOutcome", "learning_ratio", "validation_ratio"]

log = logging.getLogger(__name__)
Array = npt.NDArray[np.float64]


def _added(total: Array | None, a: Array) -> Array:
    return a if total is None else total + a


def _zeros(a: Array | None, p: int) -> Array:
    """``a`` to add a (p, p) sum to in place (copied if it is a read-only or strided
    view), or a new zero one."""
    if a is None:
        return np.zeros((p, p))
    return a if a.flags.c_contiguous and a.flags.writeable else np.array(a)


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


@dataclass
class FusedOutcome:
    """A window's fused tests: the global test (None without a fused model), the rules'
    sensitivity and min-max tests, the rules covered, the unscaled t / dof and the null."""

    global_: ChiSquareResult | None = None
    sensitivity: list[FilterTestResult] = field(default_factory=list)
    minmax: list[FilterTestResult] = field(default_factory=list)
    rules: list[int] = field(default_factory=list)
    ratio: float | None = None
    null: Literal["chi2", "empirical"] | None = None


class FusedFamily:
    """The fused tests of one fleet (module docstring)."""

    def __init__(self, cfg: MonitorConfig, centres: Array, spread: float) -> None:
        #: the output slots every filter of the fleet measures (FleetMonitor sets them)
        self.available = [0, 1, 2]
        self._lay: tuple[FusedSurrogate, RuleLayout] | None = None
        self.configure(cfg)
        self.centres = centres  # (L, 2), filled in as descriptors come
        self.spread = spread
        self.model: FusedSurrogate | None = None
        self.cal: Calibration | None = None
        #: the consequents the reference did not identify (dropped, not tested)
        self.dropped: list[str] = []
        self.clear_validation()

    def configure(self, cfg: MonitorConfig) -> None:
        """Take new options (a new calibration is the caller's call: CALIBRATION_FIELDS)."""
        self.cfg = cfg
        self.channels = [c for c in channel_indices(cfg.channels) if c in self.available]

    def clear_validation(self) -> None:
        """Forget the choice of S and the validation (a new calibration)."""
        #: whether the tests take each window's own S (target Z, whose residuals are white)
        self.own_s = False
        #: the Cov(X) factor (MonitorConfig.fused_validation_steps); None while validating
        self.scale: float | None = None
        #: the validation and learning windows' X^T V^-1 X / dof (factor and learned null)
        self.learned = LearnedNull()

    def clear(self) -> None:
        self.model, self.cal = None, None
        self.clear_validation()

    @property
    def validated(self) -> bool:
        return self.scale is not None

    # ---------------------------------------------------------------- rows and reference
    def rows(self, r: StepRows) -> FusedRows:
        """The step's TS-ARMAX rows (core.surrogate.fused_rows) of the ships in ``r``."""
        cfg = self.cfg
        return fused_rows(
            r.hy,
            r.he,
            r.hu,
            r.z,
            r.valid,
            self.centres,
            self.spread,
            target=cfg.target,
            frame=cfg.frame,
            basis=cfg.ar_basis,
            channels=self.channels,
        )

    def add_reference(self, r: StepRows, keep: npt.NDArray[np.bool_], ref: ReferenceBuffer) -> None:
        rows = self.rows(r)
        kf = np.nonzero(keep)[0]
        ref.fused.add(
            phi=rows.phi[kf],
            base=rows.base[kf],
            w=rows.w[kf],
            pos=rows.pos[kf],
            target=rows.target[kf],
            track=r.ships.astype(np.int64)[kf],
            step=np.full(kf.size, r.k, np.int64),
        )

    def calibrate(self, ctx: CalibrationContext) -> int:
        """Fit and calibrate on the reference; returns its samples."""
        rf = ctx.reference.fused
        phi, base, w, pos, target = (rf.get(k) for k in ("phi", "base", "w", "pos", "target"))
        self.model = fit_fused(phi, base, w, pos, target, self.centres, self.spread)
        keep = self.model.keep
        by_rules: dict[tuple[int, ...], list[str]] = {}
        if keep is not None:
            for i, c in enumerate(self.channels):
                for j, name in enumerate(CONSEQUENTS):
                    rules = tuple(int(x) for x in np.flatnonzero(~keep[i, :, j]))
                    if rules:
                        by_rules.setdefault(rules, []).append(f"{CHANNELS[c]}:{name}")
        self.dropped = [
            f"{', '.join(names)} (rules {', '.join(map(str, rules))})"
            for rules, names in by_rules.items()
        ]
        h, gram = self.model.primary_and_gram(phi, base, w, pos, target)
        self.own_s = self.cfg.target == "Z"
        del phi, base, w, pos, target
        self.cal = calibrate(h, gram, rf.get("track"), rf.get("step"), **ctx.lag_options)
        return int(h.shape[0])

    def reset_learning(self) -> None:
        """After a calibration: validate anew (or not at all with no validation period)."""
        self.scale = None if self.cfg.fused_validation_steps > 0 else 1.0
        self.learned = LearnedNull()

    # ---------------------------------------------------------------- a step
    def accumulate(self, r: StepRows, win: WindowSums) -> None:
        self.add_rows(self.rows(r), [win])

    def add_rows(self, rows: FusedRows, wins: list[WindowSums]) -> None:
        """Add fused rows to windows: the rows are ``len(wins)`` equal consecutive groups
        of ships, the g-th group's sums go to ``wins[g]`` (one group: a step of the fleet;
        several: what-if variants of it, as the detection benchmark runs them). The sums
        are made in each ship's own rules (:mod:`fdi_service.core.blocks`)."""
        assert self.model is not None
        lay = self._layout()
        yts, g_all, rules_all = self.model.compact_gradient(
            rows.phi, rows.base, rows.w, rows.pos, lay
        )
        res_all = yts - rows.target
        m = g_all.shape[0] // len(wins)
        for i, win in enumerate(wins):
            part = slice(i * m, (i + 1) * m)
            g, res, rules = g_all[part], res_all[part], rules_all[part]
            hrow = np.einsum("nc,ncrk->nrk", res, g)  # (m, R, k): each ship's H
            win.fused_sum = _added(win.fused_sum, compact_sum(hrow, rules, lay))
            win.fused_gram = compact_gram(g, rules, lay, _zeros(win.fused_gram, lay.p))
            if self.own_s:
                win.fused_outer = compact_gram(
                    hrow[:, None], rules, lay, _zeros(win.fused_outer, lay.p)
                )
            win.fused_n += g.shape[0]

    def _layout(self) -> RuleLayout:
        """The model's rule layout, made once per model."""
        assert self.model is not None
        if self._lay is None or self._lay[0] is not self.model:
            self._lay = (self.model, self.model.layout())
        return self._lay[1]

    # ---------------------------------------------------------------- a window
    def test(self, win: WindowSums, alpha_global: float, alpha_iso: float) -> FusedOutcome:
        """The window's fused tests at level ``alpha_global`` (global) and ``alpha_iso``
        (each rule's sensitivity and min-max tests)."""
        out = FusedOutcome()
        if self.cal is None or self.model is None:
            return out
        cfg, nl = self.cfg, self.centres.shape[0]
        assert win.fused_sum is not None and win.fused_gram is not None
        s_w = (
            None
            if win.fused_outer is None
            else window_own_covariance(win.fused_outer, win.fused_sum, win.fused_n)
        )
        x, fused_tests = LocalTests.for_window(
            self.cal,
            win.fused_sum,
            win.fused_gram,
            win.fused_n,
            s_window=s_w,
            scale=self.scale or 1.0,
        )
        shares = information_shares(
            fused_tests.m, self.cal.m, [self.model.consequent_columns(l) for l in range(nl)]
        )
        rules = [l for l in range(nl) if shares[l] >= cfg.fused_min_rule_share]
        out.rules = rules or [int(np.argmax(shares))]
        cols_of = {l: self.model.rule_columns(l) for l in out.rules}
        keep = np.sort(np.concatenate(list(cols_of.values())))
        tests = fused_tests.restricted(keep)
        xk = x[keep]
        g = tests.global_test(xk, alpha_global)
        out.ratio = g.statistic * tests.scale / max(g.dof, 1)
        out.null = "chi2"
        if (
            cfg.fused_null == "empirical"
            and self.scale is not None
            and self.learned.ready
            and out.ratio > 0
        ):
            stat = self.learned.chi2_equivalent(out.ratio, g.dof, cfg.fused_null_dof)
            g = chi2_result(stat, g.dof, g.alpha)
            out.null = "empirical"
        out.global_ = g
        sets = [np.searchsorted(keep, cols_of[l]) for l in out.rules]
        for l, cols in zip(out.rules, sets, strict=True):
            out.sensitivity.append(filter_result(tests.sensitivity_test(xk, cols, alpha_iso), l))
        for l, mm in zip(out.rules, tests.minmax_tests(xk, sets, alpha_iso), strict=True):
            out.minmax.append(filter_result(mm, l))
        return out

    def learn(self, fleet: str, d: Diagnosis, ref_end: int) -> None:
        """Count a live window towards the factor: its validation (fused_validation_steps),
        then its learning (fused_learning_steps); windows with an alarm are left out."""
        cfg = self.cfg
        if d.global_ is None or cfg.fused_validation_steps == 0:
            return
        learning = self.scale is not None
        ratio = learning_ratio(cfg, d, ref_end) if learning else validation_ratio(d)
        if ratio is not None:
            self.learned = self.learned.add(ratio)
            if learning:
                self.scale = self.learned.factor
        learned = self.learned
        if not learning and learned.count and d.step_end - ref_end >= cfg.fused_validation_steps:
            self.scale = learned.factor
            log.info(
                "fleet %s: fused test validated on %d windows, Cov(X) factor %.3f, "
                "log(t / dof) %.3f +- %.3f",
                fleet,
                learned.count,
                self.scale,
                learned.log_mean,
                learned.log_sd,
            )

    # ---------------------------------------------------------------- state
    def export(self) -> dict[str, Any]:
        return {
            "fused": self.model,
            "fused_cal": self.cal,
            "fused_own_s": self.own_s,
            "fused_scale": self.scale,
            "fused_validation": self.learned,
        }

    def restore(self, st: dict[str, Any]) -> None:
        self.model, self.cal, self.own_s = st["fused"], st["fused_cal"], st["fused_own_s"]
        self.scale, self.learned = st["fused_scale"], st["fused_validation"]
