"""The physical-parameter test (beyond the chapter): the local approach on each filter's
physical model parameters, from twins of the filter (:mod:`fdi_service.models.twins`).

Per filter and parameter the marginal 1-dof score test -- against the same parameter's scores
of the filters that share its ships (:mod:`fdi_service.core.contrast`), isolated step-down --
with the estimated change and the smallest change the window detects with probability 0.9,
at weighted Bonferroni levels (:mod:`fdi_service.core.allocation`). A filter whose model kind
has no twins (:meth:`fdi_service.models.kinds.ModelKind.twin_bank`) is not in this family.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import special

from ...core.allocation import power_levels
from ...core.contrast import (
    common_rows,
    contrast,
    contrast_sets,
    control_weights,
    filter_covariances,
)
from ...core.errors import CalibrationError
from ...core.lsa import (
    Calibration,
    calibrate,
    calibrate_window_lags,
    chi2_result,
    window_statistics,
)
from ...models.kinds import model_kind
from ...models.twins import TwinBank, score
from ...schema import PHYSICAL_PARAMETERS, EstimateArrays, FilterDescriptor, PhysicalTestResult
from ..config import MonitorConfig
from ..reference import ReferenceBuffer
from ..results import result_fields
from ..rows import PhysicalRows, StepRows
from ..sums import WindowSums, add_to
from . import CalibrationContext

__all__ = ["ContrastCalibration", "PhysicalFamily"]

log = logging.getLogger(__name__)
Array = npt.NDArray[np.float64]
_Z90 = float(-special.ndtri(0.1))


@dataclass(frozen=True)
class ContrastCalibration:
    """One cross-filter contrast of the physical test (fdi_service.core.contrast), kept
    under (tested filter, filter isolated first and left out of the controls, or None)."""

    controls: tuple[int, ...]
    beta: Array  # (len(controls), P)
    cal: Calibration  # of the contrast rows


class PhysicalFamily:
    """The physical-parameter tests of one fleet's filters (module docstring)."""

    def __init__(self, cfg: MonitorConfig, n_filters: int) -> None:
        self.cfg = cfg
        self.n_filters = n_filters
        self.twins: dict[int, TwinBank] = {}
        #: filters whose model kind has no twins (asked once, not every step)
        self.untwinned: set[int] = set()
        #: per filter, the last step's twin sensitivities: ship slots (n,) and G (n, 3, P)
        self.last_twin: dict[int, tuple[npt.NDArray[np.intp], Array]] = {}
        self.clear()

    def clear(self) -> None:
        self.cals: dict[int, Calibration] = {}
        self.contrasts: dict[tuple[int, int | None], ContrastCalibration] = {}

    def step(
        self,
        l: int,
        d: FilterDescriptor,
        b: EstimateArrays,
        idx: npt.NDArray[np.intp],
        n_slots: int,
    ) -> PhysicalRows | None:
        """Step filter l's twins (descriptor ``d``) with its batch ``b`` of the ships in slots
        ``idx``; the score rows (H, sum G^T S^-1 G, ship slots) or None."""
        if l in self.untwinned:
            return None
        twins = self.twins.get(l)
        if twins is None:
            twins = model_kind(d.model_kind).twin_bank(d, PHYSICAL_PARAMETERS)
            if twins is None:  # a kind without twins: no physical test of this filter
                self.untwinned.add(l)
                return None
            self.twins[l] = twins
        ok, g, age = twins.step(idx, b.z, b.u, n_slots)
        ok &= (age >= self.cfg.warmup) & (b.track_age >= self.cfg.warmup)
        self.last_twin[l] = (idx[ok], g[ok])
        if not ok.any():
            return None
        h, gram = score(g[ok], b.innovation[ok], b.innovation_cov[ok])
        return h, gram, idx[ok].astype(np.int64)

    def add_reference(self, r: StepRows, keep: npt.NDArray[np.bool_], ref: ReferenceBuffer) -> None:
        for l, (h, gram, slots) in r.phys.items():  # small (9 parameters): all of it
            ref.phys[l].add(
                h=h, gram=gram[None], track=slots, step=np.full(slots.size, r.k, np.int64)
            )

    def calibrate(self, ctx: CalibrationContext) -> list[int]:
        """Calibrate each filter's scores and the contrasts; the lag depths (-1: none)."""
        lags = [-1] * self.n_filters
        n_steps = ctx.reference.n_steps
        for l, st in ctx.reference.phys.items():
            if st.n == 0:
                continue
            try:
                self.cals[l] = calibrate(
                    st.get("h"),
                    st.get("gram").sum(axis=0),
                    st.get("track"),
                    st.get("step"),
                    samples_per_step=st.n / n_steps,
                    **ctx.lag_options,
                )
                lags[l] = self.cals[l].lag_depth
            except CalibrationError as exc:
                log.warning(
                    "fleet %s filter %d: physical test not calibrated: %s", ctx.fleet, l, exc
                )
        self.contrasts = self._contrast_calibration(ctx)
        return lags

    def _contrast_calibration(
        self, ctx: CalibrationContext
    ) -> dict[tuple[int, int | None], ContrastCalibration]:
        """The cross-filter contrasts of the physical test (fdi_service.core.contrast), or
        none where fewer than three filters share (90 % of) their reference rows."""
        ls = sorted(self.cals)
        if len(ls) < 3:
            return {}
        stores = [ctx.reference.phys[l] for l in ls]
        width = int(max(int(st.get("track").max()) for st in stores)) + 1
        keys = [st.get("step") * width + st.get("track") for st in stores]
        common, index = common_rows(keys)
        if common.size < 0.9 * max(k.size for k in keys):
            log.info(
                "fleet %s: physical test on the filters' own scores: they share %d of %d "
                "reference rows (contrasts need 90 %%)",
                ctx.fleet,
                common.size,
                max(k.size for k in keys),
            )
            return {}
        h = [stores[i].get("h")[index[i]] - self.cals[l].h_mean for i, l in enumerate(ls)]
        track, step = common % width, common // width
        # Bartlett lags of the contrasts: a twentieth of the reference (1500 steps: 75), where
        # the estimate's sd is ~6 % of the lag-0 variance (core.lsa.calibrate_window_lags)
        n_steps = ctx.reference.n_steps
        max_lag = max(n_steps // 20, 1)
        pos = {l: i for i, l in enumerate(ls)}
        cov = filter_covariances(h, track, step, ctx.lag_options["window_steps"])
        out: dict[tuple[int, int | None], ContrastCalibration] = {}
        try:
            for l, excluded, ctrl in contrast_sets(ls):
                beta = control_weights(cov, pos[l], [pos[c] for c in ctrl])
                rows = contrast(h[pos[l]], np.stack([h[pos[c]] for c in ctrl]), beta)
                cal = calibrate_window_lags(
                    rows,
                    self.cals[l].m * common.size,
                    track,
                    step,
                    max_lag=max_lag,
                    samples_per_step=common.size / n_steps,
                )
                out[l, excluded] = ContrastCalibration(tuple(ctrl), beta, cal)
        except CalibrationError as exc:
            log.warning("fleet %s: physical test on the filters' own scores: %s", ctx.fleet, exc)
            return {}
        return out

    def accumulate(self, r: StepRows, win: WindowSums) -> None:
        for l, (h, gram, _slots) in r.phys.items():
            self.add_rows(l, h, gram, win)

    def add_rows(self, l: int, h: Array, gram: Array, win: WindowSums) -> None:
        """Add filter l's scores H (n, P) and their summed G^T S^-1 G (P, P) to ``win``."""
        if l not in self.cals:
            return
        hs = h.sum(axis=0)
        add_to(win.phys_sum, l, hs)
        add_to(win.phys_gram, l, gram)
        add_to(win.phys_n, l, h.shape[0])

    def test(self, win: WindowSums, a_fam: float) -> list[PhysicalTestResult]:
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
        first = {l: self._statistics(win, l, None) for l in ls}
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
                if l != top and (l, top) in self.contrasts:
                    final[l] = self._statistics(win, l, top)
            if _fired({l: v for l, v in final.items() if l != top}, levels):
                # another filter still fires without the first: more than one filter is off
                # (two faulty controls drag a healthy filter's contrast as far as a faulty
                # one's), so this window is tested on the filters' own scores. Only windows
                # whose contrasts fired get here: the family-wise level is unchanged.
                final = {l: self._statistics(win, l, None, own=True) for l in ls}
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
                            **result_fields(r),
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

    def _statistics(
        self, win: WindowSums, l: int, excluded: int | None, *, own: bool = False
    ) -> tuple[int, Array, Array, Array, tuple[int, ...]]:
        """Filter l's physical X, sqrt(diag V), diag M_w and controls in this window.

        With a contrast calibration for (l, excluded) whose controls all have about the
        same samples in the window (within 5 %), X is the contrast's; else (or ``own``)
        l's own score.
        """
        n = win.phys_n[l]
        use = self.cfg.physical_contrast and not own
        cc = self.contrasts.get((l, excluded)) if use else None
        if cc is not None and all(abs(win.phys_n.get(c, 0) - n) <= 0.05 * n for c in cc.controls):

            def centred(k: int) -> Array:
                return win.phys_sum[k] - win.phys_n[k] * self.cals[k].h_mean

            total = contrast(centred(l), np.stack([centred(c) for c in cc.controls]), cc.beta)
            x, v, m_w = window_statistics(cc.cal, total, win.phys_gram[l], n)
            return n, x, np.sqrt(np.diag(v)), np.diag(m_w), cc.controls
        x, v, m_w = window_statistics(self.cals[l], win.phys_sum[l], win.phys_gram[l], n)
        return n, x, np.sqrt(np.diag(v)), np.diag(m_w), ()

    def export(self) -> dict[str, Any]:
        return {"phys_cal": self.cals, "phys_contrast": self.contrasts}

    def restore(self, st: dict[str, Any]) -> None:
        self.cals, self.contrasts = st["phys_cal"], st["phys_contrast"]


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
