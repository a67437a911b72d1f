"""The bank: each local filter's own body-frame surrogate of its next measured increment.

Per filter (core.surrogate.body_regressors), the *marginal* chi-square test of the primary
residual's own-increment components (two per output channel) joins the alarm
family, and the global test over all its parameters is reported (the sensitivity test on the full S
over-rejects: core.lsa). The reference S comes from cross-fitted residuals
(core.surrogate.cross_fitted_primary). At the calibration each filter's exact ARMAX form is
derived from its model kind (core.armax) and compared with the fitted own-output model.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import special

from ...core.armax import exact_armax, steady_state_gain
from ...core.body_frame import BODY_REGRESSORS, N_BODY, rotate_to_body
from ...core.errors import CalibrationError
from ...core.lsa import Calibration, LocalTests, calibrate, cap_tracks
from ...core.surrogate import (
    CHANNELS,
    HISTORY,
    LocalSurrogate,
    channel_indices,
    clip_radius,
    cross_fitted_primary,
    fit_local,
    stacked_sums,
)
from ...models.kinds import model_kind
from ...schema import ArmaxCheck, FilterDescriptor, FilterTestResult
from ..config import MonitorConfig
from ..reference import ReferenceBuffer
from ..results import filter_result
from ..rows import TRACK_STRIDE, StepRows
from ..sums import TrackCounts, WindowSums, add_to
from . import CalibrationContext

__all__ = ["ARMAX_TOLERANCE", "BANK_FOLDS", "BankFamily"]

log = logging.getLogger(__name__)
#: largest relative difference of the innovation gains for "descriptor agrees" (fault-free
#: runs stay well inside it; a descriptor with m11 or d11 off by tens of percent exceeds it)
ARMAX_TOLERANCE = 0.03
#: folds of the bank's cross-fitted reference residuals (core.surrogate.cross_fitted_primary)
BANK_FOLDS = 5


class BankFamily:
    """The bank tests of one fleet's filters (module docstring)."""

    def __init__(self, cfg: MonitorConfig, n_filters: int) -> None:
        self.n_filters = n_filters
        #: each filter's bounded-influence quantile (MonitorConfig.bank_clip; 1: off),
        #: set by FleetMonitor from the option or the filter's model kind
        self.clip_of: dict[int, float] = {}
        #: whether each filter's V follows the window's track lengths
        #: (MonitorConfig.traffic_variance), set as clip_of is
        self.between_of: dict[int, bool] = {}
        #: each filter's track-level bounded-influence quantile
        #: (MonitorConfig.bank_track_clip; 1: off), set as clip_of is
        self.track_clip_of: dict[int, float] = {}
        #: the output slots every filter of the fleet measures (FleetMonitor sets them)
        self.available = [0, 1, 2]
        self.configure(cfg)
        self.clear()

    def configure(self, cfg: MonitorConfig) -> None:
        """Take new options (a new calibration is the caller's call: CALIBRATION_FIELDS)."""
        self.cfg = cfg
        self.channels = [c for c in channel_indices(cfg.bank_channels) if c in self.available]
        #: the detection directions: each output's coefficients on its own two past
        #: increments (body-frame velocity and its change)
        self.columns = np.array(
            [i * N_BODY + j for i, c in enumerate(self.channels) for j in (c, 3 + c)], np.intp
        )

    def clear(self) -> None:
        self.models: dict[int, LocalSurrogate] = {}
        self.cals: dict[int, Calibration] = {}
        #: why a filter's bank model is not calibrated
        self.failures: dict[int, str] = {}
        #: the regressors each filter's reference did not identify (dropped, not tested)
        self.dropped: dict[int, list[str]] = {}

    @property
    def p(self) -> int:
        """The most parameters a filter's bank model tests (fewer where some are dropped)."""
        return max((m.p for m in self.models.values()), default=N_BODY * len(self.channels))

    def add_reference(self, r: StepRows, keep: npt.NDArray[np.bool_], ref: ReferenceBuffer) -> None:
        # the filter's own next output increment (body frame), for the ARMAX cross-check
        hy = r.hy
        own = rotate_to_body(hy[:, :, HISTORY - 1, 2], hy[:, :, HISTORY] - hy[:, :, HISTORY - 1])
        for l, (ph, ba, tg, tr) in r.bank.items():
            sel = np.nonzero(r.valid[l])[0]
            kb = np.nonzero(keep[sel])[0]
            ref.bank[l].add(
                phi=ph[kb],
                base=ba[kb],
                target=tg[kb],
                own=own[l, sel[kb]][:, self.channels],
                track=tr[kb],
                step=np.full(kb.size, r.k, np.int64),
            )

    def calibrate(self, ctx: CalibrationContext) -> tuple[list[int], list[str]]:
        """Fit and calibrate each filter's model; its lag depths (-1: none) and reasons."""
        ref = ctx.reference
        lags: list[int] = []
        reasons: list[str] = []
        for l, st in ref.bank.items():
            if st.n == 0:
                self.failures[l] = "no samples in the reference period"
                lags.append(-1)
                continue
            ph, ba, tg, stp = st.get("phi"), st.get("base"), st.get("target"), st.get("step")
            try:
                sur = fit_local(ph, ba, tg)
                q = self.clip_of.get(l, 1.0)
                if q < 1.0:
                    sur = dataclasses.replace(sur, clip=clip_radius(sur.primary(ph, ba, tg), q))
                # S from out-of-fold residuals (contiguous fifths of the reference), centred
                # on the full fit's in-sample mean (core.surrogate.cross_fitted_primary)
                fold = ((stp - ref.steps[0]) * BANK_FOLDS // ref.n_steps).astype(np.intp)
                cal = calibrate(
                    cross_fitted_primary(sur, ph, ba, tg, fold),
                    sur.gram(ph),
                    st.get("track"),
                    stp,
                    focus=sur.reduced(self.columns),
                    samples_per_step=st.n / ref.n_steps,
                    centre=sur.primary(ph, ba, tg).mean(axis=0),
                    between=self.between_of.get(l, False),
                    **ctx.lag_options,
                )
            except CalibrationError as exc:
                log.warning("fleet %s filter %d: bank not calibrated: %s", ctx.fleet, l, exc)
                self.failures[l] = f"bank model not calibrated: {exc}"
                lags.append(-1)
                continue
            if sur.keep is not None:
                self.dropped[l] = [
                    f"{CHANNELS[c]}:{BODY_REGRESSORS[j]}"
                    for i, c in enumerate(self.channels)
                    for j in np.flatnonzero(~sur.keep[i])
                ]
            self.models[l] = sur
            self.cals[l] = cal
            lags.append(cal.lag_depth)
            reasons.append(f"filter {l}: {cal.lag_reason}")
        return lags, reasons

    def armax_check(
        self, fleet: str, l: int, d: FilterDescriptor | None, ref: ReferenceBuffer
    ) -> ArmaxCheck | None:
        """Filter l's exact ARMAX form (from its model kind) beside its fitted bank model."""
        if d is None or l not in self.models or self.channels != [0, 1, 2]:
            return None
        st = ref.bank[l]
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
            log.warning("fleet %s filter %d: no ARMAX cross-check: %s", fleet, l, exc)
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

    def accumulate(self, r: StepRows, win: WindowSums) -> None:
        stacked = self._stackable(r)
        if stacked:
            self._add_stack(stacked, r, win)
        if len(stacked) < int(r.valid.any(axis=1).sum()):  # the others, filter by filter
            for l, (ph, ba, tg, tr) in r.bank.items():
                if l not in stacked:
                    self.add_rows(l, ph, ba, tg, win, tr)

    def _stackable(self, r: StepRows) -> list[int]:
        """The filters of step ``r`` whose sums :meth:`_add_stack` makes as one stack: a
        calibrated model with every regressor kept, no bounded influence and no counts per
        track, and a sample in the step, where most filters have most ships
        (:attr:`StepRows.dense`); the others go through :meth:`add_rows`."""
        if r.bank_stack is None or not r.dense:
            return []
        out, shape = [], None
        has = r.valid.any(axis=1)
        for l in np.flatnonzero(has).tolist():
            sur = self.models.get(l)
            if (
                sur is None
                or sur.kept is not None
                or sur.scale.shape != sur.theta.shape
                or sur.clip is not None
                or self.cals[l].between is not None
                or self.track_clip_of.get(l, 1.0) < 1.0
            ):
                continue
            if shape is None:
                shape = sur.theta.shape
            if sur.theta.shape == shape:
                out.append(l)
        return out

    def _add_stack(self, group: list[int], r: StepRows, win: WindowSums) -> None:
        """:meth:`add_rows` of the filters ``group`` at once, on the step's stacked rows
        with the samples that do not count weighted by zero: a step costs numpy's per-call
        overhead once, not once per filter (equal to it to rounding)."""
        st = r.bank_stack
        assert st is not None
        every = group == list(range(r.valid.shape[0]))
        pick = slice(None) if every else np.array(group)
        phi, base, target = st.phi[pick], st.base[pick], st.target[pick]
        v = r.valid[pick]
        models = [self.models[l] for l in group]
        hb, gb = stacked_sums(models, phi, base, target, v)
        counts = v.sum(axis=1)
        for g, l in enumerate(group):
            add_to(win.bank_sum, l, hb[g])
            add_to(win.bank_gram, l, gb[g])
            add_to(win.bank_n, l, int(counts[g]))

    def add_rows(
        self,
        l: int,
        phi: npt.NDArray[np.float64],
        base: npt.NDArray[np.float64],
        target: npt.NDArray[np.float64],
        win: WindowSums,
        track: npt.NDArray[np.int64] | None = None,
    ) -> None:
        """Add filter l's bank rows (regressors, base, target) to ``win`` (if calibrated);
        with their tracks (ids as in ``StepRows.bank``), also their counts per ship."""
        if l not in self.models:
            return
        sur = self.models[l]
        h = sur.primary(phi, base, target)
        hb = h.sum(axis=0)
        gb = sur.gram(phi)
        add_to(win.bank_sum, l, hb)
        add_to(win.bank_gram, l, gb)
        add_to(win.bank_n, l, phi.shape[0])
        cal = self.cals[l]
        capped = self.track_clip_of.get(l, 1.0) < 1.0
        if track is not None and (cal.between is not None or capped):
            focus = sur.reduced(self.columns)
            slots = track % TRACK_STRIDE
            tc = TrackCounts.of(slots, h[:, focus] - cal.h_mean[focus] if capped else None)
            add_to(win.bank_tracks, l, tc)

    def test(
        self, win: WindowSums, alpha: float
    ) -> tuple[list[FilterTestResult], list[FilterTestResult]]:
        """Each filter's marginal (alarm) and global (reported) tests at level ``alpha``."""
        bank: list[FilterTestResult] = []
        bank_global: list[FilterTestResult] = []
        for l in range(self.n_filters):
            if l in self.cals and win.bank_n.get(l, 0) > 0:
                tc = win.bank_tracks.get(l)
                xb, bt = LocalTests.for_window(
                    self.cals[l],
                    win.bank_sum[l],
                    win.bank_gram[l],
                    win.bank_n[l],
                    sq=None if tc is None else tc.sq,
                )
                focus = self.models[l].reduced(self.columns)
                q = self.track_clip_of.get(l, 1.0)
                if tc is not None and tc.sums is not None and q < 1.0:
                    # each ship's share of the tested components, bounded (core.lsa.cap_tracks)
                    c = float(np.sqrt(special.chdtri(focus.size, 1.0 - q)))
                    v = bt.v[np.ix_(focus, focus)]
                    xb = xb.copy()
                    total = cap_tracks(tc.sums, tc.counts, v, c)
                    xb[focus] = total / np.sqrt(win.bank_n[l])
                bank.append(filter_result(bt.marginal_test(xb, focus, alpha), l))
                bank_global.append(filter_result(bt.global_test(xb, alpha), l))
        return bank, bank_global

    def export(self) -> dict[str, Any]:
        return {"bank": self.models, "bank_cal": self.cals}

    def restore(self, st: dict[str, Any]) -> None:
        self.models, self.cals = st["bank"], st["bank_cal"]
