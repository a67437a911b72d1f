"""The tuning test (beyond the chapter): is a filter's noise tuning what it was?

A tracker whose process or measurement noise is set wrong (a CV tracker tuned for a ferry
used on a RIB, a radar's sigma wrong) keeps tracking, and the bank and fused tests, which
model how outputs follow inputs and past outputs, see little of it. What changes is the S it
reports (its Riccati recursion runs on Q and R), its innovations' size against that S, and
their correlation in time, which a mistuned gain creates (too high a gain: consecutive
innovations anti-correlated; too low: correlated). Per filter, every measured sample past its
warm-up gives four scores, from its whitened innovation w_k = L_k^-1 e_k (S_k = L_k L_k^T,
the filter's own S):

- h1 = log |w_k|^2, the log NIS;
- h2 = w_k . w_{k-1} / (|w_k| |w_{k-1}|), the cosine of consecutive whitened innovations
  where the track was measured in the previous cycle too, else 0;
- h3 = log det S_k;
- h4 = the cosine of w_k and a_k = sum_{j=2}^{WLAG} LAMBDA^(j-2) w_{k-j}, over the lags
  of the track's unbroken run of measured cycles (0 where there are none).

A gain that is off by a factor leaves a correlation at every lag, decaying as the filter's
closed loop does (for a random walk seen in noise, gamma_j = (1 - K)^(j-1) gamma_1): where
the gain is small (a ship filter that trusts its model, Ts = 1 s) the lag-1 correlation of
a tenfold Q is only -0.027 while the lags 2-10 carry -0.02 to -0.03 each, which h4 adds up;
where the gain is large (a CV tracker at 60 s) h2 holds most of it. h4 is what tells Q from
R on the ship filters: there R x1.06 changes S as Q x10 does (5 %), with no correlation.

h1, h2 and h4 are bounded-influence forms of the classical consistency statistics (NIS,
Eq. 10.190; the lag-1 autocorrelation of Eq. 10.186): on recorded AIS traffic |w|^2 has a
kurtosis up to ~90 times the Gaussian one (a manoeuvring ship's NIS reaches hundreds), which
the log and the cosine bound. None is centred on a value known in advance (E log chi2_m =
psi(m/2) + log 2, but a real tracker is not consistent: NIS 0.2-0.7 against m = 2 on the
Solent sample; S depends on the reports' timing): the local approach tests the *change* from
the reference period (:func:`fdi_service.core.lsa.calibrate`, mean and lag covariance within
tracks), with the variance of a window following its own track lengths
(:func:`fdi_service.core.lsa.between_tracks`: unlike ships have unlike means).

Per filter whose reference holds at least ``MIN_SHIPS`` ships, the 4-dof test X^T V^-1 X
joins the alarm family; it reports the size ratio exp(delta h1), the lag-1 change delta h2,
the S ratio exp(delta h3 / m) and the long-lag change delta h4 with their 95 % intervals.
Measured on the Solent replay with a tenfold white-acceleration intensity in one CV tracker
and one shared AIS feed: S ratio 3.4 (2.2-5.5), lag-1 change -0.23 +- 0.16, while the size
ratio of *every* filter swung 5-8 times with the traffic; h3 finds it there.

Where the filter's kind has noise twins (below), the test also compares the filter with its
nominal twin -- the filter its descriptor says it is, run on the same measurements: per
sample, the contrast c_k = h_k - h_k(nominal twin) of the four scores, calibrated on the
reference like them (its mean is what the user's tracker does differently from the twin:
initialisation, gating), so the test has 8 dof. The traffic moves a filter and its twin
alike and cancels in c; a mistuning does not. Measured on the Solent replay with one shared
AIS feed, where a fourfold smaller R hardly moves S (the tracks' S is the ships' motion
between reports, not the 3 m of the reports): the four scores alone detected it in 0.17 of
the windows. Where the twin reproduces the filter exactly (the simulator's filters and the
replay's trackers are the twins' own code) c is 0 fault-free, and the calibration tests it
against a floor of CONTRAST_FLOOR times each score's spread per sample.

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

from ...core.allocation import filter_levels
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

__all__ = ["LAMBDA", "TuningFamily", "TwinScores", "long_lag", "tuning_scores"]

log = logging.getLogger(__name__)
Array = npt.NDArray[np.float64]
#: |w|^2 below this is taken as this in the log NIS (a chi2_2 sample is below it with
#: probability 5e-9) [-]
NIS_FLOOR = 1e-8
#: the scores: log NIS, lag-1 cosine, log det S, long-lag cosine
P = 4
#: the long-lag score's forgetting factor: lag j >= 2 weighs LAMBDA^(j - 2). Measured on the
#: ship fleet (Ts = 1 s) with Q x10 in one filter: the whitened innovations' correlation is
#: -0.027 at lag 1 and -0.02 to -0.03 at every lag to 10; the mean cosine against the
#: weighted sum moves 2.4 times as many standard deviations as the lag-1 cosine (0.8; 2.6
#: with equal weights, which would drown a fast-decaying correlation) [-]
LAMBDA = 0.8
#: the contrasts with the nominal twin are tested against at least this share of the
#: scores' own standard deviation per sample: where the twin reproduces the filter exactly
#: they are 0 fault-free, and a change of 1 % of a score's spread is then what counts [-]
CONTRAST_FLOOR = 0.01
_LONG_WEIGHTS = LAMBDA ** np.arange(WLAG - 1, dtype=float)
#: fewest ships a filter's reference must hold for its tuning test where its variance
#: follows how the ships' own means differ (core.lsa.between_tracks), estimated from
#: one mean per ship; from G ships a 2 x 2 covariance has a relative sd of about sqrt(2 / G)
#: (0.3 at 20). Measured on the Solent sample: the filters with 10 and 13 ships fired on
#: traffic alone (a window of new, turning ships: lag-1 change +0.39, statistic 47 against
#: 13.4), those with ~70 did not.
MIN_SHIPS = 20


def long_lag(hist: Array, has: npt.NDArray[np.bool_]) -> Array:
    """The weighted sum of a track's earlier whitened innovations at lags 2 .. WLAG.

    Parameters
    ----------
    hist : (..., WLAG - 1, c) array
        The whitened innovations at lags 2, 3, ... WLAG, lag 2 first [-].
    has : (..., WLAG - 1) bool array
        Which of them belong to the sample's unbroken run of measured cycles.

    Returns
    -------
    (..., c) array
        sum_j LAMBDA^(j - 2) w_(k-j) over the lags ``has`` keeps [-].
    """
    return np.einsum("...jc,...j,j->...c", hist, has, _LONG_WEIGHTS)


def tuning_scores(
    w: Array, w_prev: Array, has_prev: npt.NDArray[np.bool_], logdet: Array, far: Array
) -> Array:
    """The scores (log NIS, lag-1 cosine, log det S, long-lag cosine) of a step's samples
    (module docstring).

    Parameters
    ----------
    w : (n, c) array
        Whitened innovations of the samples (undeclared channels 0) [-].
    w_prev : (n, c) array
        The same tracks' whitened innovations one cycle earlier [-].
    has_prev : (n,) bool array
        Which tracks were measured one cycle earlier.
    logdet : (n,) array
        log det S_k of the filter's own innovation covariance [log of m^2 per channel].
    far : (n, c) array
        The same tracks' earlier whitened innovations at lags 2 .. WLAG, summed with the
        weights LAMBDA^(j - 2) (:func:`long_lag`; 0 where there are none) [-].

    Returns
    -------
    (n, 4) array
        log |w|^2, the cosine of w and w_prev (0 without a previous measurement), log det S,
        the cosine of w and ``far`` (0 where ``far`` is 0).
    """
    q = np.einsum("ni,ni->n", w, w)
    q_prev = np.einsum("ni,ni->n", w_prev, w_prev)
    q_far = np.einsum("ni,ni->n", far, far)
    qf = np.maximum(q, NIS_FLOOR)
    cos = np.where(
        has_prev,
        np.einsum("ni,ni->n", w, w_prev) / np.sqrt(qf * np.maximum(q_prev, NIS_FLOOR)),
        0.0,
    )
    cos_far = np.where(
        q_far > 0.0, np.einsum("ni,ni->n", w, far) / np.sqrt(qf * np.maximum(q_far, NIS_FLOOR)), 0.0
    )
    return np.stack([np.log(qf), cos, logdet, cos_far], axis=1)


class TwinScores:
    """The tuning scores of one filter's noise twins, by ship slot: each twin's last WLAG
    whitened innovations (lag 1 first, for the lag-1 and long-lag cosines), how many of
    them run unbroken, and its scores of the last step."""

    def __init__(self, twins: NoiseTwins) -> None:
        self.twins = twins
        h, c = twins.n_hyp, twins.n_out
        self.hist = np.zeros((h, 0, WLAG, c))
        self.last = np.zeros((h, 0, P))
        self.run = np.zeros(0, np.int64)
        self.scored = np.zeros(0, bool)

    def _grow(self, cap: int) -> None:
        old = self.run.size
        h, c = self.twins.n_hyp, self.twins.n_out
        hist, last = np.zeros((h, cap, WLAG, c)), np.zeros((h, cap, P))
        hist[:, :old], last[:, :old] = self.hist, self.last
        run, scored = np.zeros(cap, np.int64), np.zeros(cap, bool)
        run[:old] = self.run
        self.hist, self.last, self.run, self.scored = hist, last, run, scored

    def step(self, idx: npt.NDArray[np.intp], b: EstimateArrays, n_slots: int) -> None:
        """Advance the twins with batch ``b`` of the ships in slots ``idx`` and score them."""
        out = self.twins.step(idx, b.track_age, b.z, b.u, b.measured_mask, n_slots)
        if self.twins.cap > self.run.size:
            self._grow(self.twins.cap)
        self.scored[:] = False
        sel = np.nonzero(out.ok)[0]
        if sel.size:
            s = idx[sel]
            h, c = self.twins.n_hyp, self.twins.n_out
            w, logdet = whiten_logdet(out.innovation[:, sel], out.innovation_cov[:, sel])
            hist = self.hist[:, s]  # (h, n, WLAG, c)
            has = np.arange(1, WLAG + 1)[None, :] <= self.run[s, None]  # (n, WLAG)
            far = long_lag(hist[:, :, 1:], np.broadcast_to(has[:, 1:], (h, *has[:, 1:].shape)))
            scores = tuning_scores(
                w.reshape(-1, c),
                hist[:, :, 0].reshape(-1, c),
                np.broadcast_to(has[:, 0], (h, s.size)).reshape(-1),
                logdet.reshape(-1),
                far.reshape(-1, c),
            )
            self.last[:, s] = scores.reshape(h, s.size, P)
            self.hist[:, s] = np.concatenate([w[:, :, None], hist[:, :, :-1]], axis=2)
            self.scored[s] = True
        run = np.zeros_like(self.run)
        run[idx] = np.where(out.ok, np.minimum(self.run[idx] + 1, WLAG), 0)
        self.run = run

    def scores(
        self, slots: npt.NDArray[np.intp], warmup: int
    ) -> tuple[Array, npt.NDArray[np.bool_]]:
        """Every twin's scores (H, n, 4) of ``slots`` in the last step, and which of them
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
            back = rings.hw[l, slots, WLAG - 1 :: -1]  # (n, WLAG, 3): lags 1, 2, ... WLAG
            # lag j counts where the track ran then and every cycle since was measured (its
            # whitened innovation is not the exact zero of a predict-only cycle)
            has = np.cumprod(
                (np.arange(1, WLAG + 1)[None, :] < run[l, sel, None])
                & np.any(back != 0.0, axis=-1),
                axis=1,
            ).astype(bool)
            h = tuning_scores(
                rings.hw[l, slots, WLAG],
                back[:, 0],
                has[:, 0],
                rings.logdet[l, slots],
                long_lag(back[:, 1:], has[:, 1:]),
            )
            out[l] = (h, slots)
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

    def _scored(
        self, l: int, h: Array, slots: npt.NDArray[np.intp], warmup: int
    ) -> tuple[Array, Array | None, npt.NDArray[np.bool_] | None]:
        """Filter l's rows: its scores ``h`` (n, 4), and where it has noise twins, its
        contrasts with the nominal twin on the same samples appended (n, 8; 0 where the
        twin is not past ``warmup``); the twins' scores and which count."""
        twins = self.twins.get(l)
        if twins is None:
            return h, None, None
        th, ok = twins.scores(slots, warmup)
        contrast = np.where(ok[:, None], h - th[0], 0.0)
        return np.concatenate([h, contrast], axis=1), th, ok

    def add_reference(
        self, r: StepRows, rings: TrackRings, ref: ReferenceBuffer, warmup: int
    ) -> None:
        """Keep step ``r``'s rows for the calibration (:meth:`_scored`), and sum its nominal
        noise twin's scores of the same samples past the twins' ``warmup``."""
        for l, (h, slots) in self.rows(r, rings).items():
            rows, th, ok = self._scored(l, h, slots, warmup)
            ref.tuning[l].add(h=rows, track=slots.astype(np.int64), step=np.full(slots.size, r.k))
            if th is not None and ok is not None:
                total, n = self.twin_ref.get(l, (np.zeros(P), 0))
                self.twin_ref[l] = (total + th[0, ok].sum(axis=0), n + int(ok.sum()))

    def calibrate(self, ctx: CalibrationContext) -> list[int]:
        """Calibrate each filter's rows; the lag depths (-1: none). The contrasts with the
        nominal twin get a variance floor of CONTRAST_FLOOR^2 times the scores' own: where
        the twin reproduces the filter exactly (the same code) they are 0 in the reference."""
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
                p = h.shape[1]
                own = np.var(h[:, :P], axis=0)
                self.cals[l] = calibrate(
                    h,
                    np.eye(p) * h.shape[0],
                    st.get("track"),
                    st.get("step"),
                    samples_per_step=st.n / ctx.reference.n_steps,
                    between=between,
                    focus=np.arange(P),
                    var_floor=np.concatenate([np.zeros(P), CONTRAST_FLOOR**2 * own])[:p],
                    **ctx.lag_options,
                )
                lags[l] = self.cals[l].lag_depth
            except CalibrationError as exc:
                log.warning("fleet %s filter %d: tuning test not calibrated: %s", ctx.fleet, l, exc)
                self.failures[l] = f"tuning test not calibrated: {exc}"
        return lags

    def accumulate(self, r: StepRows, rings: TrackRings, win: WindowSums, warmup: int) -> None:
        """Add step ``r``'s rows to ``win`` (:meth:`_scored`), and its noise twins' scores of
        the same samples past the twins' ``warmup`` [cycles]."""
        for l, (h, slots) in self.rows(r, rings, sorted(self.cals)).items():
            rows, th, ok = self._scored(l, h, slots, warmup)
            add_to(win.tuning_sum, l, rows.sum(axis=0))
            add_to(win.tuning_n, l, h.shape[0])
            if self.cals[l].between is not None:
                add_to(win.tuning_tracks, l, TrackCounts.of(slots))
            if th is not None and ok is not None:
                add_to(win.tuning_twin_sum, l, th[:, ok].sum(axis=1))
                add_to(win.tuning_twin_n, l, int(ok.sum()))

    def test(self, win: WindowSums, a_fam: float, power: bool) -> list[TuningTestResult]:
        """Each calibrated filter's test (8 dof with noise twins: the scores and their
        contrasts with the nominal twin; else 4), with the size ratio, the lag-1 and
        long-lag changes and the S ratio.

        The family spends ``a_fam`` times the share of the fleet's filters it tests in this
        window: uniformly, or with ``power`` by :func:`core.allocation.filter_levels` at
        each filter's noncentrality for Q or R doubled or halved (the mean over the four of
        g^T (V / n)^-1 g, g the difference of that noise twin's window mean from the nominal
        twin's: the traffic's, not the tested innovations')."""
        ls = sorted(win.tuning_n)
        stats_of = {}
        for l in ls:
            n = win.tuning_n[l]
            tc = win.tuning_tracks.get(l)
            p = win.tuning_sum[l].size
            stats_of[l] = LocalTests.for_window(
                self.cals[l], win.tuning_sum[l], np.eye(p) * n, n, sq=None if tc is None else tc.sq
            )
        made = {l: self._predicted(l, win) for l in ls}
        mu = [_design_shift(made[l], stats_of[l][1].v / win.tuning_n[l]) for l in ls]
        alphas = filter_levels(mu, a_fam * len(ls) / self.n_filters, power)
        out = []
        for l, alpha in zip(ls, alphas.tolist(), strict=True):
            n = win.tuning_n[l]
            x, tests = stats_of[l]
            r = tests.global_test(x, alpha)
            shift = x / np.sqrt(n)  # the window's mean change of each score
            half = 1.96 * np.sqrt(np.diag(tests.v) / n)
            m = self.dims.get(l, 3)
            out.append(
                TuningTestResult.model_validate(
                    {
                        **self._noise(l, made[l], shift, tests.v / n),
                        **result_fields(r),
                        "filter_id": l,
                        "size_ratio": float(np.exp(shift[0])),
                        "size_ratio_ci": (
                            float(np.exp(shift[0] - half[0])),
                            float(np.exp(shift[0] + half[0])),
                        ),
                        "lag1": float(shift[1]),
                        "lag1_ci": float(half[1]),
                        "lag_long": float(shift[3]),
                        "lag_long_ci": float(half[3]),
                        "s_ratio": float(np.exp(shift[2] / m)),
                        "s_ratio_ci": (
                            float(np.exp((shift[2] - half[2]) / m)),
                            float(np.exp((shift[2] + half[2]) / m)),
                        ),
                    }
                )
            )
        return out

    def _predicted(self, l: int, win: WindowSums) -> tuple[Array, Array] | None:
        """What each noise twin predicts for filter l's rows in this window (1 + 2 F, 8):
        its scores' mean, and its contrast with the nominal twin (its summed scores less the
        nominal's, over the window's samples); and the reference they are taken from (8,):
        the nominal twin's reference mean, and 0. None without twins' samples."""
        nt = win.tuning_twin_n.get(l, 0)
        if l not in self.twins or not nt:
            return None
        sums = win.tuning_twin_sum[l]
        total, n_ref = self.twin_ref.get(l, (np.zeros(P), 0))
        means = sums / nt
        pred = np.concatenate([means, (sums - sums[0]) / win.tuning_n[l]], axis=1)
        ref = np.concatenate([total / n_ref if n_ref else means[0], np.zeros(P)])
        return pred, ref

    def _noise(
        self, l: int, made: tuple[Array, Array] | None, shift: Array, cov: Array
    ) -> dict[str, Any]:
        """The noise twins' fit of filter l's shift (module docstring; ``made``: the twins'
        predictions, :meth:`_predicted`), as result fields."""
        if l not in self.twins:
            return {"noise_note": "this filter's model kind has no noise twins"}
        if made is None:
            return {"noise_note": "the noise twins have no sample past their warm-up"}
        pred, ref = made
        p = shift.size
        fit = fit_noise(shift, cov, FACTORS, pred[:, :p], ref[:p], self.dims.get(l, 3))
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


#: the twins' rows of the power levels' design: Q x1/2, Q x2, R x1/2, R x2
_DESIGN_ROWS = [
    1 + j * FACTORS.size + int(np.searchsorted(FACTORS, k)) for j in (0, 1) for k in (0.5, 2.0)
]


def _design_shift(made: tuple[Array, Array] | None, cov: Array) -> float:
    """sqrt of a filter's mean noncentrality at Q x2, Q x1/2, R x2, R x1/2
    (:meth:`TuningFamily.test`), from its twins' predictions ``made``; NaN without them."""
    if made is None:
        return float("nan")
    pred = made[0][:, : cov.shape[0]]
    g = pred[_DESIGN_ROWS] - pred[0]
    return float(np.sqrt(np.mean(np.einsum("di,ij,dj->d", g, np.linalg.pinv(cov), g))))
