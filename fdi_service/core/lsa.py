"""The local statistical approach: calibration and the chi-square tests (Section 10.5.5).

Notation (docs/corrections.md): primary residuals H_k (p,), reference mean h_bar, the monitored
normalised residual

.. math::  X = N^{-1/2} \\sum_k (H_k - \\bar h),

sensitivity matrix M = (1/N) J^T J (Eq. 10.198) and covariance (Eq. 10.199, corrected)

.. math::

    S = \\frac1N \\sum_k H_k H_k^T + \\sum_{m=1}^{I} \\frac1{N-m}
        \\sum_k (H_k H_{k+m}^T + H_{k+m} H_k^T).

The chapter's 10.199 lacks the 1/N of the first term and runs the lag sum to N; here lag
products are taken only within one track (one filter and ship), normalised by their count.

The tests are computed in whitened coordinates (S = L L^T, X~ = L^{-1} X, M~ = L^{-1} M), where
each is the squared norm of a projection of X~:

- global (Eq. 10.200):       t = |P_{M~} X~|^2,           chi2(rank M)
- sensitivity (Eq. 10.203):  t_phi = |P_{M~_phi} X~|^2,   chi2(dim phi)
- min-max (Eq. 10.212):      tau*_phi = |P_{(I - P_{M~_psi}) M~_phi} X~|^2, chi2(dim phi)

which equal the chapter's formulas with its slips corrected (10.206/10.208: an extra
Sigma^{-1}, minimum vs argmin). Identity used in the tests: t = t_psi + tau*_phi.

Beyond the chapter, the *marginal* test of a subset phi uses only the phi components of X:
t_phi = X_phi^T V_phi,phi^-1 X_phi, chi2(dim phi), with V_phi,phi the phi block of Cov(X).
It needs only that block, which the reference estimates well, while the sensitivity test
whitens by the full S: its small-eigenvalue directions carry estimation error that S^-1
amplifies. Measured on the own-measurement bank (p = 84, phi = the six own-increment
coefficients, figure-eight, 8 realisations x 40 windows of N = 500): the sensitivity test's
mean was 8.4 for dof 6 (8.0 % false alarms at 1 %), growing with I (12.4 at I = 10); the
marginal test's 5.8, 1.3 % and 6.1, 1.8 % (benchmarks/RESULTS.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import numpy.typing as npt
from scipy import special
from scipy.linalg import qr, solve_triangular

from .errors import CalibrationError, DimensionError
from .lags import lag_products, window_covariance
from .refcov import clip_relative, lag_depth_of, make_pd, reference_covariances

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class ChiSquareResult:
    """Result of one chi-square test (scipy.stats style)."""

    statistic: float
    dof: int
    threshold: float
    pvalue: float
    alpha: float

    @property
    def exceeded(self) -> bool:
        return self.statistic > self.threshold


def chi2_result(statistic: float, dof: int, alpha: float) -> ChiSquareResult:
    """Threshold lambda with P(chi2(dof) > lambda) = alpha (Eq. 10.201) and the p-value."""
    # scipy.special's ufuncs: the same values as stats.chi2.isf / sf at ~1/50 of the call cost
    return ChiSquareResult(
        statistic=float(statistic),
        dof=int(dof),
        threshold=float(special.chdtri(dof, alpha)),
        pvalue=float(special.chdtrc(dof, statistic)),
        alpha=float(alpha),
    )


# ------------------------------------------------------------------ calibration
@dataclass(frozen=True)
class Calibration:
    """Reference statistics of one monitored parameter vector (fused model or one filter)."""

    h_mean: Array  # (p,)
    s: Array  # (p, p)
    m: Array  # (p, p)
    lag_depth: int
    lag_reason: str
    n: int
    regularised: bool
    s_long: Array | None = None  # long-run covariance (None: the same as s)
    # lag products Gamma_0..M (M+1, p, p): S is then taken for each window's own length
    # (window_covariance), with T = the window's samples / samples_per_step, each direction
    # keeping at least the share ``floor`` of its lag-0 variance (clip_relative), or, with
    # floor = 0, every eigenvalue at least ``eig_floor`` (make_pd)
    gammas: Array | None = None
    samples_per_step: float = 0.0
    floor: float = 0.0
    eig_floor: float | None = None
    # the covariance of the tracks' own means, per sample squared (between_tracks), and the
    # reference's sum of squared track lengths over its samples, sum_t n_t^2 / N_ref
    between: Array | None = None
    ref_sq: float = 0.0

    @property
    def p(self) -> int:
        return int(self.h_mean.size)


def calibrate(
    h: Array,
    gram: Array,
    track: IntArray,
    step: IntArray,
    *,
    lag_depth: int | None = None,
    max_lag: int = 200,
    focus: npt.ArrayLike | None = None,
    window_steps: float | None = None,
    samples_per_step: float | None = None,
    centre: Array | None = None,
    between: bool = False,
    var_floor: Array | None = None,
) -> Calibration:
    """Reference mean, S and M from fault-free reference data.

    Parameters
    ----------
    h : (n, p) array
        Primary residuals of the reference samples.
    gram : (p, p) array
        J^T J summed over the reference samples (M = gram / n, Eq. 10.198).
    track, step : (n,) int arrays
        Track id (filter-and-ship) and step of each sample; lags are taken within tracks.
    lag_depth : int, optional
        Fixed I; by default chosen from the data (:func:`fdi_service.core.lags.choose_lag_depth`).
    max_lag : int
        Largest I the data-driven choice may return.
    focus : array of int, optional
        The components a marginal test will use: the data-driven I is chosen from their
        autocorrelation only.
    window_steps : float, optional
        T, the steps a test window spans per track. X of a window sums T consecutive
        samples per track, whose covariance is exactly
        Gamma_0 + sum_{m<T} (1 - m/T) (Gamma_m + Gamma_m^T), not the long-run variance:
        with T given, S carries these weights (``Calibration.s``), the long-run form is kept
        for the reference-estimation term (``Calibration.s_long``); without the weights the
        statistics of a window over-reject where the lags add variance.
    samples_per_step : float, optional
        Reference samples per step [-]. Given (with ``window_steps``), the lag products
        Gamma_0..I are kept and each window's S is weighted for its *own* length T = its
        samples / samples_per_step (:func:`window_statistics`), which equals the S above for
        a window of ``window_steps``. A window four times longer (the detection benchmark's
        N = 2000 windows on an N = 500 calibration) otherwise keeps the short window's
        weights, too small where the lags add variance.
    centre : (p,) array, optional
        The reference mean h_bar to centre on; default the mean of ``h``. For residuals
        other than the fitted model's own (cross-fitted ones,
        :func:`fdi_service.core.surrogate.cross_fitted_primary`), the model's in-sample mean.
    between : bool
        Also estimate how the tracks' own means differ (:func:`between_tracks`), so that a
        window's V follows the lengths of *its* tracks (``window_statistics(sq=...)``):
        for traffic of unlike ships (recorded AIS), not for a simulated fleet of one design.
    var_floor : (p,) array, optional
        A variance per component added to the lag-0 covariance [units of h squared]: a
        residual the reference shows (nearly) constant -- a filter's scores less those of
        its exact twin -- is then tested against this floor, not refused as linearly
        dependent.
    """
    n, p = h.shape
    if n < 5 * p:
        raise CalibrationError(f"{n} reference samples are too few for p = {p} (need >= {5 * p})")
    if gram.shape != (p, p):
        raise DimensionError(f"gram {gram.shape} does not match p = {p}")
    h_mean = h.mean(axis=0) if centre is None else np.asarray(centre, float)
    hc = h - h_mean
    lag_depth, reason = lag_depth_of(hc, track, step, lag_depth, max_lag, focus)
    vf = np.zeros(p) if var_floor is None else np.asarray(var_floor, float)
    s_win, s_long, gammas, reg, floor, how = reference_covariances(
        hc, track, step, lag_depth, window_steps, samples_per_step, vf
    )
    reason += how
    m = gram / n
    if np.linalg.matrix_rank(m) < p:
        raise CalibrationError(f"sensitivity matrix M has rank < p = {p}")
    tb, ref_sq = None, 0.0
    if between:
        tb, ref_sq = between_tracks(hc, track, step, s_long if gammas is None else gammas)
        reason += "; the tracks' own means differ: V follows each window's track lengths"
    return Calibration(
        h_mean,
        s_win,
        m,
        int(lag_depth),
        reason,
        int(n),
        reg,
        s_long,
        gammas,
        float(samples_per_step or 0.0),
        0.0,
        floor,
        between=tb,
        ref_sq=ref_sq,
    )


def cap_tracks(sums: Array, counts: npt.ArrayLike, v: Array, c: float) -> Array:
    """The total of per-track sums, each shrunk to at most c standard deviations of its own.

    Bounded influence at the level of a track (Huber's psi on each track's standardised
    sum): a filter fault moves the sums of *all* its tracks, while one unusual ship (a
    manoeuvre the reference never saw) moves one. Track t's sum s_t of n_t samples has,
    fault-free, about n_t V (V the per-sample covariance); its norm
    r_t = sqrt(s_t^T V^-1 s_t / n_t) is shrunk to c: s_t min(1, c / r_t). With c^2 a high
    chi2_p quantile, Gaussian windows are hardly changed; the capped total has a smaller
    variance than V predicts, so the test errs on the safe side. Measured on the Solent
    replay: one ship carried 41 % of the one fault-free window's bank statistic that
    exceeded its threshold.

    Parameters
    ----------
    sums : (G, p) array
        Centred sums of the tracks' primary residuals.
    counts : (G,) array
        Samples per track (0: no track; its sum is 0).
    v : (p, p) array
        Per-sample covariance of the primary residuals.
    c : float
        The radius, in standard deviations [-].

    Returns
    -------
    (p,) array
        sum_t s_t min(1, c / r_t).
    """
    n = np.maximum(np.asarray(counts, float), 1.0)
    r2 = np.einsum("tp,tp->t", sums, np.linalg.solve(v, sums.T).T) / n
    shrink = np.minimum(1.0, c / np.sqrt(np.maximum(r2, 1e-300)))
    return np.asarray(shrink @ sums)


def between_tracks(
    hc: Array, track: IntArray, step: IntArray, within: Array
) -> tuple[Array, float]:
    """The covariance B of the tracks' own mean residuals, and sum_t n_t^2 / N.

    Recorded traffic is not one fleet of one design: a tanker at anchor, a ferry and a RIB
    give a CV tracker innovations of other sizes and correlations, so the primary residuals
    of one track share a mean of their own, b_t, which differs from the next track's. A
    window's sum over its tracks then has (random effects, tracks independent)

    .. math::  \\mathrm{Cov}\\Big(\\sum_t s_t\\Big) = \\sum_t n_t W_{n_t} + \\sum_t n_t^2 B,

    with W_T the within-track covariance over T steps (Bartlett weights, :func:`window_covariance`)
    and B = Cov(b_t). The second term grows with the square of the track lengths: a window
    in which one ship stays long (measured on the Solent sample: one ship 41 % of a false
    alarm's statistic) has far more variance than the reference's S scaled to N. B is
    estimated by the method of moments from the reference's per-track sums s_t,
    B = sum_t (s_t s_t^T - n_t W_{n_t}) / sum_t n_t^2, its negative directions clipped to 0
    (no excess: the tracks are alike, as in the simulator).

    Parameters
    ----------
    hc : (n, p) array
        Centred reference residuals.
    track, step : (n,) int arrays
        Track and step of each sample.
    within : (p, p) or (M + 1, p, p) array
        The long-run within-track covariance, or the lag products Gamma_0..M
        (:func:`fdi_service.core.lags.lag_products`), weighted per track for its span.

    Returns
    -------
    B : (p, p) array
        Covariance of the track means [residual units squared].
    ref_sq : float
        sum_t n_t^2 / N over the reference's tracks [samples].
    """
    tracks, inv = np.unique(track, return_inverse=True)
    p = hc.shape[1]
    sums = np.zeros((tracks.size, p))
    np.add.at(sums, inv, hc)
    n_t = np.bincount(inv, minlength=tracks.size).astype(float)
    outer = np.einsum("ti,tj->ij", sums, sums)
    if within.ndim == 3:
        first = np.full(tracks.size, np.iinfo(np.int64).max)
        last = np.full(tracks.size, np.iinfo(np.int64).min)
        np.minimum.at(first, inv, step)
        np.maximum.at(last, inv, step)
        span = (last - first + 1).astype(float)
        w = np.zeros((p, p))
        for t_span in np.unique(span):
            w += n_t[span == t_span].sum() * window_covariance(within, float(t_span))
    else:
        w = n_t.sum() * within
    sq = float(n_t @ n_t)
    b, _ = make_pd((outer - w) / sq, 0.0)
    return b, sq / hc.shape[0]


def calibrate_window_lags(
    h: Array,
    gram: Array,
    track: IntArray,
    step: IntArray,
    *,
    max_lag: int,
    samples_per_step: float,
    max_rel_sd: float = 0.15,
) -> Calibration:
    """Reference statistics of residuals whose lags matter up to the window's length.

    For residuals with small correlations at many lags that add up over a window -- the
    cross-filter contrasts of :mod:`fdi_service.core.contrast`, whose lags *cancel* most of
    their variance -- a lag depth chosen where the autocorrelation "dies out" misses them.
    Here every lag m <= ``max_lag`` is kept (Gamma_m, :func:`lag_products`) and each
    window's covariance is the Bartlett sum over its own length T
    (:func:`window_covariance`, in :func:`window_statistics`). Bartlett's estimate over M
    lags from n samples has a standard deviation of about sqrt(2 M / 3 n) of the lag-0
    variance, so M is kept to a small share of the reference (the monitor: 1/20 of its
    steps). Truncating lags that cancel variance errs on the safe side (a larger V).

    Where the lags cancel nearly all of it, the estimate is mostly noise -- it came out
    negative for d33 contrasts over windows of 250 steps -- and a test that divides by it
    fires at random. So every direction keeps at least the share
    phi = sqrt(2 M / 3 n) / ``max_rel_sd`` of its lag-0 variance: down to phi the estimate's
    noise is at most ``max_rel_sd`` of it (a larger relative error fattens the tails that a
    test at alpha / 72 reads: with 0.5 the chi2(1) test at 1e-3 fires ten times too often).

    Parameters
    ----------
    h, gram, track, step
        As for :func:`calibrate`.
    max_lag : int
        M, the lags kept [steps].
    samples_per_step : float
        Reference samples per step [-], to turn a window's samples into its steps T.
    max_rel_sd : float
        Largest relative standard deviation of a window's variance estimate [-] (above).
    """
    n, p = h.shape
    if n < 5 * p:
        raise CalibrationError(f"{n} reference samples are too few for p = {p} (need >= {5 * p})")
    h_mean = h.mean(axis=0)
    gammas = lag_products(h - h_mean, track, step, max_lag)
    if float(np.linalg.eigvalsh(gammas[0]).min()) <= 0:
        raise CalibrationError("the reference primary residuals are linearly dependent")
    share = min(1.0, float(np.sqrt(2 * max_lag / (3 * n))) / max_rel_sd)
    g = gammas[1:].sum(axis=0)
    s_long = clip_relative(gammas[0] + g + g.T, gammas[0], share)
    m = gram / n
    if np.linalg.matrix_rank(m) < p:
        raise CalibrationError(f"sensitivity matrix M has rank < p = {p}")
    reason = (
        f"all lags to {max_lag} kept; Bartlett sums over each window's own length, each "
        f"direction at least {share:.2f} of its lag-0 variance"
    )
    return Calibration(
        h_mean, s_long, m, max_lag, reason, n, False, s_long, gammas, samples_per_step, share
    )


# ------------------------------------------------------------------ tests
def window_statistics(
    cal: Calibration,
    h_sum: Array,
    gram_sum: Array,
    n: int,
    s_window: Array | None = None,
    sq: float | None = None,
) -> tuple[Array, Array, Array]:
    """X, its covariance V under H0 and the window's M, from a window's running sums.

    Parameters
    ----------
    cal : Calibration
        Reference statistics (theta0 and h_bar were estimated on ``cal.n`` samples).
    h_sum : (p,) array
        Sum of the primary residuals H_k over the window.
    gram_sum : (p, p) array
        Sum of J_k^T J_k over the window.
    n : int
        Number of samples N in the window.
    s_window : (p, p) array, optional
        The window's own covariance of its primary residuals, to use instead of the
        reference's S (:func:`window_own_covariance`); the estimation term stays the
        reference's.
    sq : float, optional
        sum_t n_t^2 / N over the window's tracks [samples]: with a calibration that has
        ``between`` (:func:`between_tracks`), V gains sq B and the estimation term of h_bar
        its share ref_sq B.

    Returns
    -------
    x : (p,) array
        X = N^{-1/2} sum_k (H_k - h_bar) (Eq. 10.196).
    v : (p, p) array
        Cov(X) under H0. theta0 (least squares) and h_bar (a mean) carry estimation error
        from the N_ref reference samples, which enters X as an independent term
        -sqrt(N) M_w (theta0_hat - theta0) of covariance (N / N_ref) M_w M^-1 S M^-1 M_w, with
        M_w the window's sensitivity matrix (Eq. 10.198 over the window) and M the
        reference's: V = S + (N / N_ref) M_w M^-1 S M^-1 M_w. When the window's regressors
        are distributed as the reference's, M_w = M and V = (1 + N / N_ref) S. Without the
        term, a window of N = N_ref / 4 carries 25 % excess variance, and far more where the
        traffic in the window differs from the reference's.
    m_w : (p, p) array
        The window's sensitivity matrix M_w = gram_sum / N.
    """
    if n <= 0:
        raise ValueError("no samples in the window")
    x = (h_sum - n * cal.h_mean) / np.sqrt(n)
    m_w = gram_sum / n
    a = np.linalg.solve(cal.m, m_w)  # M^-1 M_w
    s_long = cal.s if cal.s_long is None else cal.s_long
    s = cal.s
    if s_window is not None:
        s = s_window
    elif cal.gammas is not None:
        s = window_covariance(cal.gammas, n / cal.samples_per_step)
        if cal.floor > 0:
            s = clip_relative(s, cal.gammas[0], cal.floor)
        else:
            s, _ = make_pd(s, cal.eig_floor)
    if cal.between is not None:
        s = s + (sq if sq is not None else cal.ref_sq) * cal.between
        s_long = s_long + cal.ref_sq * cal.between
    v = s + (n / cal.n) * (a.T @ s_long @ a)
    v, _ = make_pd(v)
    return x, v, m_w


def window_own_covariance(outer_sum: Array, h_sum: Array, n: int) -> Array:
    """The window's own covariance of its primary residuals (lag 0, centred on its mean).

    For residuals white in time (the fused model with target Z: e is the measurement's
    prediction error; the autocorrelation of H stays below 0.01 at lags 1-400 on the
    reference), Cov(sum_k H_k) over a window is sum_k Cov(H_k), which the window's own
    outer products estimate without assuming anything of the regressors or of how the noise
    depends on them. The reference's S averages H H^T over the *reference's* traffic: a
    window in which a cell holds more of the ships has more variance in that rule's
    components (measured: per-component variances of X 2-23 times the reference's). An
    estimate from the window's own rows, sum_k J_k^T Sigma_e J_k with the reference's
    Sigma_e, was tried first: it assumes the noise independent of the regressors, and in
    one circle realisation of the benchmark it ran at 1.2-2.9 times its dof where the
    reference's S gave 0.6-1.1. With this estimate the tests use Hotelling's T^2
    distribution (``LocalTests(hotelling_n=n)``).

    Parameters
    ----------
    outer_sum : (p, p) array
        sum_k H_k H_k^T over the window's n samples.
    h_sum : (p,) array
        sum_k H_k.
    n : int
        Samples in the window (more than 1).

    Returns
    -------
    (p, p) array
        The unbiased sample covariance (divisor n - 1).
    """
    if n <= 1:
        raise ValueError(f"{n} samples: a covariance needs at least 2")
    m = h_sum / n
    return np.asarray((outer_sum - n * np.outer(m, m)) / (n - 1))


def information_shares(m_w: Array, m_ref: Array, groups: list[npt.NDArray[np.intp]]) -> Array:
    """Each parameter group's information in a window, as a share of the reference's, (G,).

    rho_g = tr(M_w[g, g]) / tr(M[g, g]): the window's mean sensitivity to the group's
    parameters against the reference's mean (1: the window visits the group as the reference
    did; 0.02: at a fiftieth of the rate). The fused tests pass the consequents of each rule
    (cell) and leave out the rules under ``MonitorConfig.fused_min_rule_share``: where a
    window's traffic barely reaches a cell, the few far, low-membership samples that reach
    its rule carry the TS model's misfit in the tails of the membership, not information on
    the rule. Measured in one circle realisation of the benchmark: a rule at rho = 0.01-0.03
    in three windows of 2000 carried the fused statistic to 1.8-3.0 times its dof; without
    it those windows ran at 1.2-1.6 times a dof of 69. Over 25 offline realisations (seeds
    1-12 on the circle and the eight, and that one), a share of 0.1 left out a rule in 4 %
    of the windows and brought the circle's false-alarm rate at alpha = 1 % from 0.009 to
    0.006 (N = 500) and from 0.010 to 0.006 (N = 2000); the eight's did not move. Kish's
    effective sample size of the rule's memberships does not see this: a cell that many
    samples reach with small memberships has many effective samples, all of them far.
    """
    out = np.empty(len(groups))
    for i, g in enumerate(groups):
        ref = float(np.trace(m_ref[np.ix_(g, g)]))
        out[i] = float(np.trace(m_w[np.ix_(g, g)])) / ref if ref > 0 else 0.0
    return out


def hotelling_equivalent(t2: float, dof: int, n: int) -> float:
    """The chi2(dof) value with the p-value of Hotelling's T^2 = ``t2`` (dof, n samples).

    T^2 = X^T S^-1 X with S estimated on the window's n samples is distributed as
    dof (n - 1) / (n - dof) F(dof, n - dof); the chi2 quantiles would over-reject (at
    p = 92, n = 500 the mean is 23 % above dof). Where the p-value underflows, the F
    statistic times dof (asymptotically the same) is returned, so the result is finite.
    """
    if n <= dof + 1:
        return t2
    f = t2 * (n - dof) / (dof * (n - 1))
    pval = float(special.fdtrc(dof, n - dof, f))
    if pval < 1e-300:
        return f * dof
    return float(special.chdtri(dof, pval))


class LocalTests:
    """The global, sensitivity and min-max tests for X ~ N(M dtheta, V) (module docstring)."""

    def __init__(
        self, v: Array, m: Array, hotelling_n: int | None = None, scale: float = 1.0
    ) -> None:
        self.p = int(v.shape[0])
        self.v = v
        #: samples S was estimated on, where it is the window's own (hotelling_equivalent)
        self.hotelling_n = hotelling_n
        #: divides every statistic, after the conversion to its chi2 value (for_window)
        self.scale = scale
        self.m = m

    # factorisations on first use: the fused tests build a window's full tests only to take
    # the part its visited rules span (restricted)
    @cached_property
    def _chol(self) -> Array:
        return np.asarray(np.linalg.cholesky(self.v), dtype=np.float64)

    @cached_property
    def _mt(self) -> Array:
        return self._whiten(self.m)

    @cached_property
    def _q_all(self) -> Array:
        if self._mt.size == 0:
            return self._basis(self._mt)
        q, _, _, rank = self._pivoted  # the basis of _basis, from the QR minmax_tests shares
        return np.asarray(q[:, :rank])

    @classmethod
    def for_window(
        cls,
        cal: Calibration,
        h_sum: Array,
        gram_sum: Array,
        n: int,
        s_window: Array | None = None,
        scale: float = 1.0,
        sq: float | None = None,
    ) -> tuple[Array, LocalTests]:
        """X and the tests of one window (see :func:`window_statistics`).

        ``scale`` is the fused test's out-of-sample variance factor c, measured on the
        fault-free windows after the reference (the monitor's validation period) as the mean
        of their statistic / dof. Every statistic is divided by it after its conversion to
        the chi2 value (hotelling_equivalent), the scale c was measured on; without that
        conversion this is Cov(X) = c V. So statistic * scale is the window's unscaled value.
        """
        x, v, m_w = window_statistics(cal, h_sum, gram_sum, n, s_window, sq)
        return x, cls(v, m_w, hotelling_n=None if s_window is None else n, scale=scale)

    def restricted(self, keep: npt.ArrayLike) -> LocalTests:
        """The tests of the components ``keep`` of X alone, on the parameters ``keep``.

        X_keep ~ N(M_keep,keep dtheta_keep, V_keep,keep): the marginal of X, with the other
        parameters taken as not moving. Column indices of the tests of the result refer to
        positions in ``keep``. The fused tests use it to leave out the rules a window barely
        visits (:func:`information_shares`).
        """
        k = np.asarray(keep)
        return LocalTests(self.v[np.ix_(k, k)], self.m[np.ix_(k, k)], self.hotelling_n, self.scale)

    def _result(self, statistic: float, dof: int, alpha: float) -> ChiSquareResult:
        if self.hotelling_n is not None:
            statistic = hotelling_equivalent(statistic, dof, self.hotelling_n)
        return chi2_result(statistic / self.scale, dof, alpha)

    def _whiten(self, a: Array) -> Array:
        return np.asarray(solve_triangular(self._chol, a, lower=True))

    @staticmethod
    def _basis(a: Array) -> Array:
        """Orthonormal basis of col(a), rank-revealing through the column-pivoted QR.

        |R_ii| decrease, and |R_00| is within sqrt(k) of the largest singular value, so the
        SVD's rank rule (sigma > sigma_max max(shape) eps) carries over; LAPACK's pivoted QR
        is ~3.5x faster than the SVD on the 92 x 69 blocks of the min-max test, and a window
        needs ~17 of them.
        """
        if a.size == 0:
            return np.zeros((a.shape[0], 0))
        q, r, _ = qr(a, mode="economic", pivoting=True)
        d = np.abs(np.diag(r))
        rank = int(np.sum(d > d[0] * max(a.shape) * np.finfo(float).eps)) if d[0] > 0 else 0
        return np.asarray(q[:, :rank])

    def global_test(self, x: Array, alpha: float) -> ChiSquareResult:
        """Global chi-square test, Eq. 10.200."""
        proj = self._q_all.T @ self._whiten(x)
        return self._result(float(proj @ proj), self._q_all.shape[1], alpha)

    def sensitivity_test(self, x: Array, cols: npt.ArrayLike, alpha: float) -> ChiSquareResult:
        """Sensitivity test for the parameter subset ``cols``, Eq. 10.203."""
        q = self._basis(self._mt[:, np.asarray(cols)])
        proj = q.T @ self._whiten(x)
        return self._result(float(proj @ proj), q.shape[1], alpha)

    def marginal_test(self, x: Array, cols: npt.ArrayLike, alpha: float) -> ChiSquareResult:
        """Chi-square test of the components ``cols`` of X alone (module docstring)."""
        c = np.asarray(cols)
        xc = x[c]
        return self._result(float(xc @ np.linalg.solve(self.v[np.ix_(c, c)], xc)), c.size, alpha)

    @cached_property
    def _pivoted(self) -> tuple[Array, Array, npt.NDArray[np.intp], int]:
        """The column-pivoted QR of the whitened M, Q (p, p'), R (p', p'), the pivots and
        the rank (the rule of :meth:`_basis`)."""
        a = self._mt
        q, r, piv = qr(a, mode="economic", pivoting=True)
        d = np.abs(np.diag(r))
        eps = np.finfo(float).eps
        rank = int(np.sum(d > d[0] * max(a.shape) * eps)) if d.size and d[0] > 0 else 0
        return q, r, piv, rank

    def minmax_tests(
        self, x: Array, col_sets: list[npt.NDArray[np.intp]], alpha: float
    ) -> list[ChiSquareResult]:
        """The min-max test (Eq. 10.212) of each column set, from one factorisation.

        :meth:`minmax_test` projects out the other columns with a QR of M_t[:, rest] per
        set: O(L p^3) for L sets, the cost that stopped the fused tests at 4 x 4 grids (a
        6 x 6 window took ~30 GFlop). Where the whitened M has full column rank the same
        statistic follows from the least-squares fit of all parameters at once (Frisch-
        Waugh-Lovell): with A = M_t, G = A^T A and theta_hat = G^-1 A^T y (y the whitened X),
        the component of A_c orthogonal to the other columns, a, has a^T a =
        [(G^-1)_cc]^-1 and a^T y = [(G^-1)_cc]^-1 theta_hat_c, so the statistic is
        theta_hat_c^T [(G^-1)_cc]^-1 theta_hat_c on |c| degrees of freedom. With
        A P = Q R (pivoted), theta_hat[P] = R^-1 Q^T y and G^-1 = P R^-1 R^-T P^T: one QR
        and one triangular inverse, O(p^3) for every set together. A rank-deficient M
        falls back to :meth:`minmax_test` per set (its bases handle the deficiency).
        """
        q, r, piv, rank = self._pivoted
        if rank < r.shape[0]:
            return [self.minmax_test(x, c, alpha) for c in col_sets]
        y = self._whiten(x)
        theta = np.empty(r.shape[0])
        theta[piv] = solve_triangular(r, q.T @ y)
        w = solve_triangular(r, np.eye(r.shape[0]))  # R^-1 (upper)
        at = np.empty_like(w)
        at[piv] = w  # rows of P R^-1: G^-1 = at at^T
        out = []
        for c in col_sets:
            c = np.asarray(c)
            gc = at[c] @ at[c].T
            tc = theta[c]
            out.append(self._result(float(tc @ np.linalg.solve(gc, tc)), c.size, alpha))
        return out

    def minmax_test(self, x: Array, cols: npt.ArrayLike, alpha: float) -> ChiSquareResult:
        """Min-max test for the subset ``cols``, robust to the other parameters, Eq. 10.212."""
        cols = np.asarray(cols)
        rest = np.setdiff1d(np.arange(self._mt.shape[1]), cols)
        a = self._mt[:, cols]
        if rest.size:
            qb = self._basis(self._mt[:, rest])
            a = a - qb @ (qb.T @ a)
        q = self._basis(a)
        proj = q.T @ self._whiten(x)
        return self._result(float(proj @ proj), q.shape[1], alpha)
