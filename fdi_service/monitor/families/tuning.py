"""The tuning test (beyond the chapter): is a filter's noise tuning what it was?

A tracker whose process or measurement noise is set wrong (a CV tracker tuned for a ferry
used on a RIB, a radar's sigma wrong) keeps tracking, and the bank and fused tests, which
model how outputs follow inputs and past outputs, see little of it. What changes is the S it
reports (its Riccati recursion runs on Q and R), its innovations' size against that S, and
their correlation in time, which a mistuned gain creates (too high a gain: consecutive
innovations anti-correlated; too low: correlated). Per filter, every measured sample past its
warm-up gives three scores, from its whitened innovation w_k = L_k^-1 e_k (S_k = L_k L_k^T,
the filter's own S):

- h1 = log |w_k|^2, the log NIS;
- h2 = w_k . w_{k-1} / (|w_k| |w_{k-1}|), the cosine of consecutive whitened innovations
  where the track was measured in the previous cycle too, else 0;
- h3 = log det S_k.

h1 and h2 are bounded-influence forms of the classical consistency statistics (NIS,
Eq. 10.190; the lag-1 autocorrelation of Eq. 10.186): on recorded AIS traffic |w|^2 has a
kurtosis up to ~90 times the Gaussian one (a manoeuvring ship's NIS reaches hundreds), which
the log and the cosine bound. None is centred on a value known in advance (E log chi2_m =
psi(m/2) + log 2, but a real tracker is not consistent: NIS 0.2-0.7 against m = 2 on the
Solent sample; S depends on the reports' timing): the local approach tests the *change* from
the reference period (:func:`fdi_service.core.lsa.calibrate`, mean and lag covariance within
tracks), with the variance of a window following its own track lengths
(:func:`fdi_service.core.lsa.between_tracks`: unlike ships have unlike means).

Per filter whose reference holds at least ``MIN_SHIPS`` ships, the 3-dof test X^T V^-1 X
joins the alarm family; it reports the size ratio exp(delta h1), the lag-1 change delta h2
and the S ratio exp(delta h3 / m) with their 95 % intervals. Measured on the Solent replay
with a tenfold white-acceleration intensity in one CV tracker and one shared AIS feed: S
ratio 3.4 (2.2-5.5), lag-1 change -0.23 +- 0.16, while the size ratio of *every* filter
swung 5-8 times with the traffic; h3 finds it there.

Which noise is off, and by how much, the filter's noise twins say
(:mod:`fdi_service.models.noise_twins`, for the kinds that have them): copies of the filter
run on its own measurements with Q or R times k on a log grid; the window's mean scores of
each twin minus the nominal twin's are the shifts that hypothesis predicts, and
:func:`~fdi_service.core.noise_fit.fit_noise` picks the kind and factor whose predicted
shift is nearest the observed one in the test's metric (V / n), with a profile interval.
The signs already say much: Q too large raises S and lowers the size and the lag-1
correlation (too high a gain); R too large raises S, lowers the size and raises the
correlation (too low a gain). A fired test whose change one scaling explains is raised as
``tuning:l:q_scale`` or ``tuning:l:r_scale``.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from typing import Any

import numpy as np
import numpy.typing as npt

from ...core.consistency import whiten_logdet
from ...core.errors import CalibrationError
from ...core.lsa import Calibration, LocalTests, calibrate
from ...core.noise_fit import fit_noise
from ...models.kinds import model_kind
from ...models.noise_twins import FACTORS, NoiseTwins
from ...schema import EstimateArrays, FilterDescriptor, TuningTestResult
from ..reference import ReferenceBuffer
from ..results import result_fields
from ..rows import StepRows
from ..sums import TrackCounts, WindowSums, add_to
from ..tracks import WLAG, TrackRings
from . import CalibrationContext

__all__ = ["TuningFamily", "TwinScores", "tuning_scores"]

log = logging.getLogger(__name__)
Array = npt.NDArray[np.float64]
#: |w|^2 below this is taken as this in the log NIS (a chi2_2 sample is below it with
#: probability 5e-9) [-]
NIS_FLOOR = 1e-8
#: the scores: log NIS, lag-1 cosine, log det S
P = 3
#: fewest ships a filter's reference must hold for its tuning test where its variance
#: follows how the ships' own means differ (core.lsa.between_tracks), estimated from
#: one mean per ship; from G ships a 2 x 2 covariance has a relative sd of about sqrt(2 / G)
#: (0.3 at 20). Measured on the Solent sample: the filters with 10 and 13 ships fired on
#: traffic alone (a window of new, turning ships: lag-1 change +0.39, statistic 47 against
#: 13.4), those with ~70 did not.
MIN_SHIPS = 20


def tuning_scores(w: Array, w_prev: Array, has_prev: npt.NDArray[np.bool_], logdet: Array) -> Array:
    """The scores (log NIS, lag-1 cosine, log det S) of a step's samples (module docstring).

    Parameters
    ----------
    w : (n, 3) array
        Whitened innovations of the samples (undeclared channels 0) [-].
    w_prev : (n, 3) array
        The same tracks' whitened innovations one cycle earlier [-].
    has_prev : (n,) bool array
        Which tracks were measured one cycle earlier.
    logdet : (n,) array
        log det S_k of the filter's own innovation covariance [log of m^2 per channel].

    Returns
    -------
    (n, 3) array
        log |w|^2, the cosine of w and w_prev (0 without a previous measurement), log det S.
    """
    q = np.einsum("ni,ni->n", w, w)
    q_prev = np.einsum("ni,ni->n", w_prev, w_prev)
    dot = np.einsum("ni,ni->n", w, w_prev)
    norm = np.sqrt(np.maximum(q, NIS_FLOOR) * np.maximum(q_prev, NIS_FLOOR))
    cos = np.where(has_prev, dot / norm, 0.0)
    return np.stack([np.log(np.maximum(q, NIS_FLOOR)), cos, logdet], axis=1)


class TwinScores:
    """The tuning scores of one filter's noise twins, by ship slot: each twin's last whitened
    innovation (for the lag-1 cosine) and its scores of the last step."""

    def __init__(self, twins: NoiseTwins) -> None:
        self.twins = twins
        h, c = twins.n_hyp, twins.n_out
        self.w_prev = np.zeros((h, 0, c))
        self.last = np.zeros((h, 0, P))
        self.has_prev = np.zeros(0, bool)
        self.scored = np.zeros(0, bool)

    def _grow(self, cap: int) -> None:
        old = self.has_prev.size
        h, c = self.twins.n_hyp, self.twins.n_out
        w_prev, last = np.zeros((h, cap, c)), np.zeros((h, cap, P))
        w_prev[:, :old], last[:, :old] = self.w_prev, self.last
        has_prev, scored = np.zeros(cap, bool), np.zeros(cap, bool)
        has_prev[:old] = self.has_prev
        self.w_prev, self.last, self.has_prev, self.scored = w_prev, last, has_prev, scored

    def step(self, idx: npt.NDArray[np.intp], b: EstimateArrays, n_slots: int) -> None:
        """Advance the twins with batch ``b`` of the ships in slots ``idx`` and score them."""
        out = self.twins.step(idx, b.track_age, b.z, b.u, b.measured_mask, n_slots)
        if self.twins.cap > self.has_prev.size:
            self._grow(self.twins.cap)
        self.scored[:] = False
        sel = np.nonzero(out.ok)[0]
        if sel.size:
            s = idx[sel]
            h, c = self.twins.n_hyp, self.twins.n_out
            w, logdet = whiten_logdet(out.innovation[:, sel], out.innovation_cov[:, sel])
            prev = np.broadcast_to(self.has_prev[s], (h, s.size)).reshape(-1)
            scores = tuning_scores(
                w.reshape(-1, c), self.w_prev[:, s].reshape(-1, c), prev, logdet.reshape(-1)
            )
            self.last[:, s] = scores.reshape(h, s.size, P)
            self.w_prev[:, s] = w
            self.scored[s] = True
        gone = np.ones(self.has_prev.size, bool)
        gone[idx] = False
        self.has_prev[gone] = False
        self.has_prev[idx] = out.ok

    def scores(
        self, slots: npt.NDArray[np.intp], warmup: int
    ) -> tuple[Array, npt.NDArray[np.bool_]]:
        """Every twin's scores (H, n, 3) of ``slots`` in the last step, and which of them
        count: scored then, past ``warmup`` cycles of the twins' track."""
        ok = self.scored[slots] & (self.twins.age[slots] >= warmup)
        return self.last[:, slots], ok


class TuningFamily:
    """The tuning tests of one fleet's filters (module docstring)."""

    def __init__(self, n_filters: int) -> None:
        self.n_filters = n_filters
        #: each filter's number of outputs m (FleetMonitor sets them; default 3)
        self.dims: dict[int, int] = {}
        #: whether each filter's V follows the window's track lengths
        #: (MonitorConfig.traffic_variance, as for the bank; FleetMonitor sets them)
        self.between_of: dict[int, bool] = {}
        #: each filter's noise twins, and the filters whose kind has none
        self.twins: dict[int, TwinScores] = {}
        self.untwinned: set[int] = set()
        self.clear()

    def clear(self) -> None:
        self.cals: dict[int, Calibration] = {}
        #: per filter, the nominal noise twin's summed scores (3,) and count over the
        #: reference period (noise_twins.fit_noise's reference)
        self.twin_ref: dict[int, tuple[Array, int]] = {}
        #: why a filter's tuning test is not calibrated
        self.failures: dict[int, str] = {}

    @staticmethod
    def rows(
        r: StepRows, rings: TrackRings, filters: Iterable[int] | None = None
    ) -> dict[int, tuple[Array, npt.NDArray[np.intp]]]:
        """Per filter (of ``filters``, default all), the scores (n, 3) of step ``r``'s samples
        and their ship slots."""
        out = {}
        run = rings.run[:, r.ships]
        for l in range(r.valid.shape[0]) if filters is None else filters:
            sel = np.nonzero(r.valid[l])[0]
            if not sel.size:
                continue
            slots = r.ships[sel]
            hw = rings.hw[l, slots]
            prev = hw[:, WLAG - 1]
            # measured one cycle earlier: the track ran then and its whitened innovation is
            # not the exact zero of a predict-only cycle
            has_prev = (run[l, sel] > 1) & np.any(prev != 0.0, axis=-1)
            out[l] = (tuning_scores(hw[:, WLAG], prev, has_prev, rings.logdet[l, slots]), slots)
        return out

    def step_twins(
        self,
        l: int,
        d: FilterDescriptor,
        b: EstimateArrays,
        idx: npt.NDArray[np.intp],
        n_slots: int,
    ) -> None:
        """Advance filter l's noise twins (descriptor ``d``) with its batch ``b`` of the ships
        in slots ``idx``; a kind without twins is asked once."""
        if l in self.untwinned:
            return
        twins = self.twins.get(l)
        if twins is None:
            made = model_kind(d.model_kind).noise_twins(d)
            if made is None:
                self.untwinned.add(l)
                return
            twins = self.twins[l] = TwinScores(made)
        twins.step(idx, b, n_slots)

    def add_reference(
        self, r: StepRows, rings: TrackRings, ref: ReferenceBuffer, warmup: int
    ) -> None:
        """Keep step ``r``'s scores for the calibration, and sum its nominal noise twin's
        scores of the same samples past the twins' ``warmup``."""
        for l, (h, slots) in self.rows(r, rings).items():
            ref.tuning[l].add(h=h, track=slots.astype(np.int64), step=np.full(slots.size, r.k))
            twins = self.twins.get(l)
            if twins is not None:
                th, ok = twins.scores(slots, warmup)
                total, n = self.twin_ref.get(l, (np.zeros(P), 0))
                self.twin_ref[l] = (total + th[0, ok].sum(axis=0), n + int(ok.sum()))

    def calibrate(self, ctx: CalibrationContext) -> list[int]:
        """Calibrate each filter's scores; the lag depths (-1: none)."""
        lags = [-1] * self.n_filters
        for l, st in ctx.reference.tuning.items():
            if st.n == 0:
                continue
            ships = int(np.unique(st.get("track")).size)
            between = self.between_of.get(l, True)
            if between and ships < MIN_SHIPS:
                self.failures[l] = (
                    f"tuning test not calibrated: {ships} ships in the reference period "
                    f"(it needs {MIN_SHIPS}: its variance comes from how ships differ)"
                )
                continue
            try:
                h = st.get("h")
                self.cals[l] = calibrate(
                    h,
                    np.eye(P) * h.shape[0],
                    st.get("track"),
                    st.get("step"),
                    samples_per_step=st.n / ctx.reference.n_steps,
                    between=between,
                    **ctx.lag_options,
                )
                lags[l] = self.cals[l].lag_depth
            except CalibrationError as exc:
                log.warning("fleet %s filter %d: tuning test not calibrated: %s", ctx.fleet, l, exc)
                self.failures[l] = f"tuning test not calibrated: {exc}"
        return lags

    def accumulate(self, r: StepRows, rings: TrackRings, win: WindowSums, warmup: int) -> None:
        """Add step ``r``'s scores to ``win``, and its noise twins' scores of the same
        samples past the twins' ``warmup`` [cycles]."""
        for l, (h, slots) in self.rows(r, rings, sorted(self.cals)).items():
            add_to(win.tuning_sum, l, h.sum(axis=0))
            add_to(win.tuning_n, l, h.shape[0])
            if self.cals[l].between is not None:
                add_to(win.tuning_tracks, l, TrackCounts.of(slots))
            twins = self.twins.get(l)
            if twins is not None:
                th, ok = twins.scores(slots, warmup)
                add_to(win.tuning_twin_sum, l, th[:, ok].sum(axis=1))
                add_to(win.tuning_twin_n, l, int(ok.sum()))

    def test(self, win: WindowSums, alpha: float) -> list[TuningTestResult]:
        """Each calibrated filter's 3-dof test at level ``alpha`` (per filter), with the size
        ratio, the lag-1 change and the S ratio."""
        out = []
        for l in sorted(win.tuning_n):
            n = win.tuning_n[l]
            tc = win.tuning_tracks.get(l)
            x, tests = LocalTests.for_window(
                self.cals[l], win.tuning_sum[l], np.eye(P) * n, n, sq=None if tc is None else tc.sq
            )
            r = tests.global_test(x, alpha)
            shift = x / np.sqrt(n)  # the window's mean change of each score
            half = 1.96 * np.sqrt(np.diag(tests.v) / n)
            m = self.dims.get(l, 3)
            out.append(
                TuningTestResult.model_validate(
                    {
                        **self._noise(l, win, shift, tests.v / n),
                        **result_fields(r),
                        "filter_id": l,
                        "size_ratio": float(np.exp(shift[0])),
                        "size_ratio_ci": (
                            float(np.exp(shift[0] - half[0])),
                            float(np.exp(shift[0] + half[0])),
                        ),
                        "lag1": float(shift[1]),
                        "lag1_ci": float(half[1]),
                        "s_ratio": float(np.exp(shift[2] / m)),
                        "s_ratio_ci": (
                            float(np.exp((shift[2] - half[2]) / m)),
                            float(np.exp((shift[2] + half[2]) / m)),
                        ),
                    }
                )
            )
        return out

    def _noise(self, l: int, win: WindowSums, shift: Array, cov: Array) -> dict[str, Any]:
        """The noise twins' fit of filter l's shift (module docstring), as result fields."""
        if l not in self.twins:
            return {"noise_note": "this filter's model kind has no noise twins"}
        nt = win.tuning_twin_n.get(l, 0)
        if not nt:
            return {"noise_note": "the noise twins have no sample past their warm-up"}
        total, n_ref = self.twin_ref.get(l, (np.zeros(P), 0))
        fit = fit_noise(
            shift,
            cov,
            FACTORS,
            win.tuning_twin_sum[l] / nt,
            total / n_ref if n_ref else None,
            self.dims.get(l, 3),
        )
        return {
            "noise_kind": fit.kind,
            "noise_scale": fit.factor,
            "noise_scale_ci": fit.factor_ci,
            "noise_misfit": fit.statistic,
            "noise_note": fit.note,
        }

    def export(self) -> dict[str, Any]:
        return {"tuning_cal": self.cals, "tuning_twin_ref": self.twin_ref}

    def restore(self, st: dict[str, Any]) -> None:
        self.cals = st.get("tuning_cal", {})
        self.twin_ref = st.get("tuning_twin_ref", {})
