"""Classical consistency tests of a Kalman filter (Section 10.5.4) and the MSE baseline.

Per local filter, over a window of N samples pooled over the ships it tracks, from running
sums (:class:`ConsistencySums`, mergeable with ``+``):

- time-averaged NIS (Eqs. 10.182-10.185, 10.190): the sum of e^T S^-1 e over N samples is
  chi2(N m) under H0 (m = 3 outputs); two-sided, bounds [zeta1, zeta2] on the average;
- whiteness (Eqs. 10.186-10.187, 10.191-10.192): with the whitened innovations
  w_k = L_k^-1 e_k (S_k = L_k L_k^T), rho_j = sum_k w_k^T w_{k-j} / (m n_j) has variance
  1 / (m n_j) under H0; Q = sum_j m n_j rho_j^2 is chi2(J) over the chosen lags (a
  portmanteau form of the chapter's per-lag bands +-1.96 / sqrt(N));
- normalised mean error (Eqs. 10.188-10.189): N |mean(w)|^2 is chi2(m);
- the MSE test of Table 10.5: the mean squared innovation against its reference value,
  one-sided, ratio > 1 + z_{1-alpha} sd with sd^2 = kappa (1 / N + 1 / N_ref) and
  kappa = Var(|e|^2) / E(|e|^2)^2 measured on the reference (:attr:`ConsistencySums.kappa`).
  The chapter's style of threshold, sd^2 = 2 / (N m), holds for m Gaussian channels of equal
  variance and an exact reference. Here |e|^2 adds m^2 and rad^2, the heading's share is
  ~1e-5, so |e|^2 is ~chi2(2), kappa ~ 1, not 2 / 3; and the reference mean is itself an
  estimate. With both, sd at N = 2000 against a 12,000-sample reference is 0.024, not 0.018:
  the old threshold fired in 0.03-0.08 of fault-free windows at alpha = 1 % (family of 4).

NIS needs honest innovation covariances; on manoeuvres a filter that is over-confident fails
it while the LSA estimates its S from data (corrections §10).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from scipy import special

Array = npt.NDArray[np.float64]

WHITENESS_LAGS: tuple[int, ...] = (1, 2, 5, 10)


def whiten(innovation: Array, cov: Array) -> Array:
    """w = L^-1 e with S = L L^T, shapes (n, m) and (n, m, m)."""
    return whiten_logdet(innovation, cov)[0]


def whiten_logdet(innovation: Array, cov: Array) -> tuple[Array, Array]:
    """w = L^-1 e (..., m) and log det S (...) from one Cholesky factor S = L L^T.

    For m = 3 (a pose: every ship filter's outputs) the factor and the forward substitution
    are written out over the stack: ``np.linalg`` on a stack of 3 x 3 matrices (a Cholesky,
    then a general solve of the triangle) took 90 us at 143 ships, this 25 us; a tenth of a
    shard's step. Equal to it to rounding (1e-14).

    Raises
    ------
    numpy.linalg.LinAlgError
        Where some S is not positive definite.
    """
    if cov.shape[-1] != 3:
        chol = np.linalg.cholesky(cov)
        w = np.linalg.solve(chol, innovation[..., None])[..., 0]
        return w, 2.0 * np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(axis=-1)
    f = cov.reshape(*cov.shape[:-2], 9)
    a, b, c, d, g, h = f[..., 0], f[..., 3], f[..., 6], f[..., 4], f[..., 7], f[..., 8]
    with np.errstate(divide="ignore", invalid="ignore"):  # a zero pivot: raised below
        l00 = np.sqrt(np.maximum(a, 0.0))
        l10, l20 = b / l00, c / l00
        d11 = d - l10 * l10
        l11 = np.sqrt(np.maximum(d11, 0.0))
        l21 = (g - l20 * l10) / l11
        d22 = h - l20 * l20 - l21 * l21
    if not bool(np.minimum(np.minimum(a, d11), d22).min(initial=1.0) > 0):  # NaN: False
        raise np.linalg.LinAlgError("Matrix is not positive definite")
    l22 = np.sqrt(d22)
    w = np.empty(np.broadcast_shapes(innovation.shape, cov.shape[:-1]))
    w[..., 0] = innovation[..., 0] / l00
    w[..., 1] = (innovation[..., 1] - l10 * w[..., 0]) / l11
    w[..., 2] = (innovation[..., 2] - l20 * w[..., 0] - l21 * w[..., 1]) / l22
    return w, np.log(a) + np.log(d11) + np.log(d22)


@dataclass(frozen=True)
class StepTotals:
    """The sums :class:`ConsistencySums` keeps, of one step, per row of a stack (a local
    filter each): samples n (L,), NIS (L,) [-], whitened sum (L, m) [-], squared innovation
    and its square (L,) [m^2, m^4], lag counts and products (L, J) [-]."""

    n: npt.NDArray[np.int64]
    nis: Array
    w_sum: Array
    sq: Array
    sq2: Array
    lag_n: Array
    lag_sum: Array


def step_totals(
    innovation: Array,
    w: Array,
    w_lagged: Array,
    lag_ok: npt.NDArray[np.bool_],
    valid: npt.NDArray[np.bool_] | None = None,
) -> StepTotals:
    """The sums of a step's samples for every row at once: raw innovations (L, n, m),
    whitened (L, n, m), whitened at k - j for each lag (L, n, J, m), which of those exist
    (L, n, J); ``valid`` (L, n) which samples count (default all; the others' values must
    be finite, they are multiplied by zero). One pass over the stack instead of one per
    filter: the step's cost is numpy's per-call overhead at a shard's size."""
    v = np.ones(innovation.shape[:2]) if valid is None else valid.astype(float)
    ok = lag_ok if valid is None else lag_ok & valid[..., None]
    q = np.einsum("lnm,lnm->ln", innovation, innovation) * v
    prod = np.einsum("lnm,lnjm->lnj", w, w_lagged) * ok
    return StepTotals(
        n=v.sum(axis=1).astype(np.int64),
        nis=np.einsum("ln,lnm,lnm->l", v, w, w),
        w_sum=np.einsum("ln,lnm->lm", v, w),
        sq=q.sum(axis=1),
        sq2=np.einsum("ln,ln->l", q, q),
        lag_n=ok.sum(axis=1).astype(float),
        lag_sum=prod.sum(axis=1),
    )


@dataclass
class ConsistencySums:
    """Running sums of one filter's innovations over a window."""

    m: int = 3
    n: int = 0
    nis: float = 0.0
    w_sum: Array = field(default_factory=lambda: np.zeros(3))
    sq: float = 0.0  # sum of |e|^2 [m^2]
    sq2: float = 0.0  # sum of |e|^4 [m^4]
    lag_n: Array = field(default_factory=lambda: np.zeros(len(WHITENESS_LAGS)))
    lag_sum: Array = field(default_factory=lambda: np.zeros(len(WHITENESS_LAGS)))

    def add(
        self, innovation: Array, w: Array, w_lagged: Array, lag_ok: npt.NDArray[np.bool_]
    ) -> None:
        """Add samples: raw innovations (n, m), whitened (n, m), whitened at k - j for each lag
        (n, J, m) and which of those exist (n, J)."""
        t = step_totals(innovation[None], w[None], w_lagged[None], lag_ok[None])
        self.add_totals(t, 0)

    def add_totals(self, t: StepTotals, row: int) -> None:
        """Add row ``row`` of :func:`step_totals`."""
        self.n += int(t.n[row])
        self.nis += float(t.nis[row])
        self.w_sum = self.w_sum + t.w_sum[row]
        self.sq += float(t.sq[row])
        self.sq2 += float(t.sq2[row])
        self.lag_n = self.lag_n + t.lag_n[row]
        self.lag_sum = self.lag_sum + t.lag_sum[row]

    def __add__(self, other: ConsistencySums) -> ConsistencySums:
        return ConsistencySums(
            self.m,
            self.n + other.n,
            self.nis + other.nis,
            self.w_sum + other.w_sum,
            self.sq + other.sq,
            self.sq2 + other.sq2,
            self.lag_n + other.lag_n,
            self.lag_sum + other.lag_sum,
        )

    @property
    def mse(self) -> float:
        """Mean squared innovation per sample [m^2 and rad^2 summed]."""
        return self.sq / max(self.n, 1)

    @property
    def kappa(self) -> float:
        """Relative variance of the squared innovation, Var(|e|^2) / E(|e|^2)^2 [-] (nan
        without samples): 2 / m for m Gaussian channels of equal variance."""
        if self.n == 0 or self.sq <= 0:
            return float("nan")
        return max(self.sq2 * self.n / (self.sq * self.sq) - 1.0, 0.0)


@dataclass(frozen=True)
class ConsistencyResult:
    nis_mean: float
    nis_bounds: tuple[float, float]
    nis_pvalue: float
    whiteness: float
    whiteness_dof: int
    whiteness_threshold: float
    whiteness_pvalue: float
    nme: float
    nme_threshold: float
    nme_pvalue: float
    mse: float
    mse_reference: float
    mse_ratio: float
    mse_threshold: float
    mse_pvalue: float

    @property
    def failed(self) -> list[str]:
        out = []
        if not self.nis_bounds[0] <= self.nis_mean <= self.nis_bounds[1]:
            out.append("nis")
        if self.whiteness > self.whiteness_threshold:
            out.append("whiteness")
        if self.nme > self.nme_threshold:
            out.append("nme")
        if self.mse_ratio > self.mse_threshold:
            out.append("mse")
        return out


def consistency_tests(
    s: ConsistencySums, alpha: float, reference: ConsistencySums | None
) -> ConsistencyResult:
    """The tests of the module docstring at significance ``alpha`` each.

    Parameters
    ----------
    s : ConsistencySums
        The window's sums.
    alpha : float
        Significance of each test [-].
    reference : ConsistencySums or None
        The fault-free reference period's sums of the same filter, for the MSE test (its
        results are nan without them).
    """
    if s.n == 0:
        raise ValueError("no samples")
    dof = s.n * s.m
    # scipy.special's chi-square ufuncs (scipy.stats would add ~45 MB to the service)
    lo, hi = special.chdtri(dof, 1 - alpha / 2) / s.n, special.chdtri(dof, alpha / 2) / s.n
    cdf, sf = special.chdtr(dof, s.nis), special.chdtrc(dof, s.nis)
    ok = s.lag_n > 0
    rho = np.where(ok, s.lag_sum / (s.m * np.maximum(s.lag_n, 1)), 0.0)
    q = float(np.sum(s.m * s.lag_n * rho * rho))
    jdof = int(ok.sum())
    nme = float(s.w_sum @ s.w_sum / s.n)
    z = -special.ndtri(alpha)
    nan = float("nan")
    ref_mse, sd = nan, nan
    if reference is not None and reference.n > 0 and reference.mse > 0:
        ref_mse = reference.mse
        sd = float(np.sqrt(reference.kappa * (1.0 / s.n + 1.0 / reference.n)))
    ratio = s.mse / ref_mse if ref_mse > 0 else nan
    return ConsistencyResult(
        nis_mean=s.nis / s.n,
        nis_bounds=(float(lo), float(hi)),
        nis_pvalue=float(min(1.0, 2 * min(cdf, sf))),
        whiteness=q,
        whiteness_dof=jdof,
        whiteness_threshold=float(special.chdtri(max(jdof, 1), alpha)),
        whiteness_pvalue=float(special.chdtrc(max(jdof, 1), q)),
        nme=nme,
        nme_threshold=float(special.chdtri(s.m, alpha)),
        nme_pvalue=float(special.chdtrc(s.m, nme)),
        mse=s.mse,
        mse_reference=ref_mse,
        mse_ratio=ratio,
        mse_threshold=float(1.0 + z * sd),
        mse_pvalue=float(special.ndtr(-(ratio - 1.0) / sd)) if sd > 0 else nan,
    )
