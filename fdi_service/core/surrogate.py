"""The Takagi-Sugeno / ARMAX surrogate of the fuzzy Kalman filter (Eqs. 10.171, 10.177, 10.213).

Rule ``l`` (local filter ``l``), output channel ``i``:

.. math::

    \\bar y_{l,i}(k) = a_1 y_{l,i}(k-1) + a_2 y_{l,i}(k-2) + a_3 y_{l,i}(k-3)
                     + b^T u^*(k-1) + c_1 \\varepsilon_{l,i}(k-1),

with :math:`u^* = R(\\psi)\\tau` the earth-frame input (Eq. 10.177, one step shifted so that the
predicted sample is ``k``). Seven consequents per rule and channel. The fused output is
:math:`\\hat y_{TS} = \\sum_l w_l \\bar y_l` (Eq. 10.214).

Two bases for the autoregressive block are offered:

``levels``
    The chapter's AR(3) on the outputs, in the well-conditioned basis
    :math:`[y(k-1), \\Delta y(k-1), \\Delta^2 y(k-1)]` (corrections §2).
``increments`` (default)
    AR(3) on the increments :math:`\\Delta y`, predicting :math:`y(k) - y(k-1)` from
    :math:`[\\Delta y(k-1), \\Delta y(k-2), \\Delta y(k-3)]`. This is the levels model of order 4
    with a unit root imposed. Why: the exact ARMAX form of a local KF of the ship has a unit
    root in every output channel (positions and heading integrate velocities, Eq. 10.162), and
    the level regressors are non-stationary (positions sweep the area, the unwrapped heading
    grows by 2 pi per lap), so in the levels basis any error of the fitted level coefficient
    times the level shift between reference and test window biases X and miscalibrates the
    test. The increments basis keeps seven consequents per rule and channel.

Parameters are handled in a scaled coordinate (each regressor divided by its RMS on the
reference data); every test statistic is invariant to that reparametrisation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt
import scipy.linalg as sla

from .blocks import RuleLayout, active_rules, compact_gram, compact_sum, scatter
from .body_frame import turned
from .errors import CalibrationError, DimensionError
from .fusion import output_centre_gradient, weights

Array = npt.NDArray[np.float64]
Basis = Literal["increments", "levels"]

CHANNELS: tuple[str, ...] = ("x", "y", "psi")
N_CONSEQUENTS = 7
#: the names of the fused model's consequents per rule and channel (regressors)
CONSEQUENTS: tuple[str, ...] = ("ar1", "ar2", "ar3", "u_1", "u_2", "u_3", "eps")
HISTORY = 4  # past outputs needed per sample: y(k-4) ... y(k-1)


def channel_indices(channels: tuple[str, ...] | list[str]) -> list[int]:
    """Indices of named output channels (``x``, ``y``, ``psi``)."""
    out = []
    for c in channels:
        if c not in CHANNELS:
            raise ValueError(f"unknown channel {c!r}; choose from {CHANNELS}")
        out.append(CHANNELS.index(c))
    if not out or len(set(out)) != len(out):
        raise ValueError(f"channels {channels!r} must be a non-empty set")
    return out


def regressors(
    hist: Array, u: Array, eps: Array, basis: Basis = "increments"
) -> tuple[Array, Array]:
    """Regressors of the ARMAX consequents for predicting sample ``k``.

    Parameters
    ----------
    hist : (..., 4, C) array
        Past outputs y(k-4), ..., y(k-1) of the channels [m or rad].
    u : (..., 3) array
        Earth-frame input u*(k-1) [N, N, N m].
    eps : (..., C) array
        Innovations at k-1 [m or rad].
    basis : {"increments", "levels"}
        Autoregressive basis (module docstring).

    Returns
    -------
    phi : (..., C, 7) array
        Regressors per channel.
    base : (..., C) array
        The part of the prediction that carries no parameter: y(k-1) for ``increments``
        (prediction = base + phi @ theta), 0 for ``levels``.
    """
    hist = np.asarray(hist, float)
    if hist.shape[-2] != HISTORY:
        raise DimensionError(f"hist must hold {HISTORY} past outputs, got shape {hist.shape}")
    c = hist.shape[-1]
    y1, y2, y3, y4 = (hist[..., HISTORY - j, :] for j in (1, 2, 3, 4))
    if basis == "increments":
        ar = np.stack([y1 - y2, y2 - y3, y3 - y4], axis=-1)
        base = y1
    elif basis == "levels":
        ar = np.stack([y1, y1 - y2, y1 - 2.0 * y2 + y3], axis=-1)
        base = np.zeros_like(y1)
    else:
        raise ValueError(f"unknown basis {basis!r}")
    uu = np.broadcast_to(np.asarray(u, float)[..., None, :], (*ar.shape[:-1], 3))
    phi = np.concatenate([ar, uu, np.asarray(eps, float)[..., None]], axis=-1)
    if phi.shape[-2] != c:
        raise DimensionError("eps and hist disagree on the number of channels")
    return phi, base


def _rms_scale(cols: Array) -> Array:
    return _scale_from_mean_square(np.mean(cols * cols, axis=0))


def _scale_from_mean_square(ms: Array) -> Array:
    s = np.sqrt(ms)
    return np.where(s > 0, s, 1.0)


def _chunk_rows(phi: Array, budget: int = 16 << 20) -> int:
    """Rows of a chunk whose fused gradient temporaries fit in ``budget`` bytes."""
    _, nl, c, q = phi.shape
    return max(256, budget // (8 * c * (c * nl * q + c * nl * q + 2 * nl)))


def _lstsq(a: Array, b: Array) -> Array:
    if a.shape[0] < a.shape[1]:
        raise CalibrationError(f"{a.shape[0]} reference samples for {a.shape[1]} consequents")
    sol, _res, rank, _sv = np.linalg.lstsq(a, b, rcond=None)
    if rank < a.shape[1]:
        raise CalibrationError(f"reference regressors have rank {rank} < {a.shape[1]}")
    return np.asarray(sol)


def identifiable(a: Array) -> npt.NDArray[np.bool_]:
    """Which columns of the (scaled) regressor matrix ``a`` (n, q) the data identify.

    A column that is zero on all rows (an input a filter does not have, the heading terms of a
    filter that measures none) or a linear combination of the others cannot be fitted; it is
    dropped, and the test runs on the remaining parameters. Column-pivoted QR, with the rank
    rule of ``numpy.linalg.lstsq`` (|r_jj| > |r_11| max(n, q) eps): the columns pivoted to
    the front up to the rank are kept.
    """
    n, q = a.shape
    keep = np.zeros(q, bool)
    if n == 0 or not np.any(a):
        return keep
    r, piv = sla.qr(a, mode="r", pivoting=True)
    d = np.abs(np.diag(r))
    rank = int(np.sum(d > d[0] * max(n, q) * np.finfo(float).eps))
    keep[piv[:rank]] = True
    return keep


def _positions(
    kept: npt.NDArray[np.intp] | None, cols: npt.NDArray[np.intp]
) -> npt.NDArray[np.intp]:
    """Positions among the ``kept`` flat indices of ``cols`` (dropped ones left out; all kept
    when ``kept`` is None)."""
    if kept is None:
        return cols
    at = _position_or(kept, cols, -1)
    return at[at >= 0]


def _position_or(
    kept: npt.NDArray[np.intp], cols: npt.NDArray[np.intp], dropped: int
) -> npt.NDArray[np.intp]:
    """Positions among the ``kept`` flat indices (sorted) of ``cols``, ``dropped`` where a
    column is not kept (any shape)."""
    pos = np.searchsorted(kept, cols)
    hit = kept[np.minimum(pos, kept.size - 1)] == cols if kept.size else np.zeros(cols.shape, bool)
    return np.where(hit, pos, dropped).astype(np.intp)


def _fit_kept(
    a: Array, b: Array, keep: npt.NDArray[np.bool_] | None
) -> tuple[Array, npt.NDArray[np.bool_]]:
    """Least squares on the identifiable columns of ``a``; (solution with zeros at the
    dropped columns, keep mask)."""
    if keep is None:
        keep = identifiable(a)
    sol = np.zeros(a.shape[1])
    if keep.all():
        sol = _lstsq(a, b)
    elif keep.any():
        sol[keep] = _lstsq(a[:, keep], b)
    else:
        raise CalibrationError("no regressor is identifiable on the reference")
    return sol, keep


# ------------------------------------------------------------------ one filter (the bank)
@dataclass(frozen=True)
class LocalSurrogate:
    """One local filter's own ARMAX model: all tested channels, q consequents each.

    ``theta`` and ``scale`` have shape (C, q); the scaled parameter is ``theta * scale``.
    ``keep`` (C, q) marks the consequents the reference identified (:func:`identifiable`);
    the dropped ones stay 0 and are not tested: p counts the kept ones, and H, J and the
    Gram matrix have one column per kept consequent (channel-major).
    """

    theta: Array
    scale: Array
    keep: npt.NDArray[np.bool_] | None = None
    #: bounded influence (:func:`clip_scores`): W (p, p) and the radius c; None: off
    clip: tuple[Array, float] | None = None

    @property
    def kept(self) -> npt.NDArray[np.intp] | None:
        """Flat indices (into C q) of the tested consequents; None: all of them."""
        if self.keep is None or self.keep.all():
            return None
        return np.flatnonzero(self.keep)

    @property
    def p(self) -> int:
        return int(self.theta.size if self.keep is None else self.keep.sum())

    def reduced(self, columns: npt.ArrayLike) -> npt.NDArray[np.intp]:
        """Positions among the tested parameters of the flat indices ``columns`` (those
        dropped are left out)."""
        return _positions(self.kept, np.asarray(columns, np.intp))

    def residual(self, phi: Array, base: Array, target: Array) -> Array:
        """e = prediction - target, shape (n, C) [m or rad]."""
        return base + np.einsum("nij,ij->ni", phi, self.theta) - target

    def gradient(self, phi: Array) -> Array:
        """d(prediction)/d(scaled theta): (n, C, p), block-diagonal over channels."""
        n, c, q = phi.shape
        g = np.zeros((n, c, c, q))
        idx = np.arange(c)
        g[:, idx, idx, :] = phi / self.scale
        out = g.reshape(n, c, c * q)
        kept = self.kept
        return out if kept is None else out[:, :, kept]

    def gram(self, phi: Array) -> Array:
        """sum_k J_k^T J_k over the samples (block-diagonal), (p, p)."""
        ps = phi / self.scale
        c, q = self.theta.shape
        out = np.zeros((c, q, c, q))
        for i in range(c):
            out[i, :, i, :] = ps[:, i, :].T @ ps[:, i, :]
        g = out.reshape(c * q, c * q)
        kept = self.kept
        return g if kept is None else g[np.ix_(kept, kept)]

    def primary(self, phi: Array, base: Array, target: Array) -> Array:
        """Primary residual H = sum_i e_i d(y_i)/d(theta) (Eq. 10.193), shape (n, p)."""
        e = self.residual(phi, base, target)
        h = (e[..., None] * phi / self.scale).reshape(phi.shape[0], -1)
        kept = self.kept
        h = h if kept is None else h[:, kept]
        return h if self.clip is None else clip_scores(h, *self.clip)


def stacked_sums(
    models: list[LocalSurrogate],
    phi: Array,
    base: Array,
    target: Array,
    valid: npt.NDArray[np.bool_],
) -> tuple[Array, Array]:
    """``primary(...).sum(axis=0)`` and :meth:`LocalSurrogate.gram` of G models at once,
    on stacked rows phi (G, n, C, q), base and target (G, n, C), ``valid`` (G, n) which
    rows count (the others weigh zero; their values must be finite). Every model keeps all
    its consequents and has no bounded influence, and all have one shape (C, q). Returns
    H sums (G, C q) and Gram matrices (G, C q, C q), equal to the per-model ones to
    rounding: one pass instead of one per model, where numpy's per-call overhead is the
    cost."""
    theta = np.stack([m.theta for m in models])  # (G, C, q)
    scale = np.stack([m.scale for m in models])
    g_n, _, c, q = phi.shape
    every = bool(valid.all())  # the usual step: nothing to weigh by zero
    ps = phi / scale[:, None]
    e = base + np.einsum("gnij,gij->gni", phi, theta) - target
    e = e if every else e * valid[..., None]
    hb = np.einsum("gni,gniq->giq", e, ps).reshape(g_n, c * q)
    psv = ps if every else ps * valid[..., None, None]
    blocks = np.matmul(psv.transpose(0, 2, 3, 1), ps.transpose(0, 2, 1, 3))  # (G, C, q, q)
    full = np.zeros((g_n, c, q, c, q))
    for i in range(c):
        full[:, i, :, i, :] = blocks[:, i]
    return hb, full.reshape(g_n, c * q, c * q)


def clip_radius(h: Array, quantile: float) -> tuple[Array, float]:
    """W = (H^T H / n)^+ of reference scores H (n, p) and the ``quantile`` of their norms
    sqrt(h W h^T): the radius beyond which :func:`clip_scores` shrinks a sample's score."""
    w = np.linalg.pinv(h.T @ h / max(h.shape[0], 1))
    d = np.sqrt(np.maximum(np.einsum("np,pq,nq->n", h, w, h), 0.0))
    return np.asarray(w), float(np.quantile(d, quantile)) if d.size else 0.0


def clip_scores(h: Array, w: Array, c: float) -> Array:
    """Bounded-influence scores: h_k min(1, c / |h_k|_W) (Huber's psi on the score norm).

    Why: on recorded traffic a few manoeuvring ships give scores far in the tail (the fourth
    moment of |h|_W reached 30-90 times the Gaussian one on the Solent replay, against 2 for
    the simulator's ships), so a window's sum follows whichever ships happen to turn in it,
    and the bank fired in 20-33 % of fault-free windows at a level of 0.25 %. Shrinking the
    outlying samples to the reference's 99th percentile keeps the bulk, where a mistuned
    gain shows, and the test's covariance is calibrated on the same shrunk scores
    (the local approach on a robust score; Huber, *Robust Statistics*, 1981, Ch. 4).
    """
    d = np.sqrt(np.maximum(np.einsum("np,pq,nq->n", h, w, h), 0.0))
    return h * np.minimum(1.0, c / np.maximum(d, 1e-300))[:, None]


def fit_local(
    phi: Array, base: Array, target: Array, keep: npt.NDArray[np.bool_] | None = None
) -> LocalSurrogate:
    """Least-squares consequents per channel on reference data (the chapter's theta*).

    The consequents the reference does not identify are dropped (:func:`identifiable`), or
    those of ``keep`` (C, q) are fitted if given (a cross-fit keeps the full fit's).
    """
    n, c, q = phi.shape
    scale = np.stack([_rms_scale(phi[:, i, :]) for i in range(c)])
    thetas, keeps = [], []
    for i in range(c):
        sol, k = _fit_kept(
            phi[:, i, :] / scale[i], target[:, i] - base[:, i], None if keep is None else keep[i]
        )
        thetas.append(sol / scale[i])
        keeps.append(k)
    kept = np.stack(keeps)
    return LocalSurrogate(theta=np.stack(thetas), scale=scale, keep=None if kept.all() else kept)


def cross_fitted_primary(
    sur: LocalSurrogate, phi: Array, base: Array, target: Array, fold: npt.NDArray[np.intp]
) -> Array:
    """Out-of-fold primary residuals H (n, p): each fold's rows under consequents fitted on
    the other folds, in ``sur``'s (the full fit's) scaled coordinates.

    A test window's H comes from a model fitted on *other* data, the reference, whose
    in-sample residuals are orthogonal to its regressors by construction. Where the model
    is only an approximation -- the own-output bank: its targets carry no noise, its
    residual is the ARMAX form's misfit of the filter -- the in-sample residuals understate
    what a new window sees, and a covariance estimated from them is too small. Out-of-fold
    residuals estimate it honestly (cross-fitting). Measured (figure-eight, independent
    sensors, 12 realisations x 64 fault-free windows, each filter's 6-dof marginal test at
    alpha / 4 = 0.25 %, S weighted for each window's own length): own-output bank with
    in-sample S 0.62 % of the windows at N = 500 and 0.91 % at N = 2000, with 5 contiguous
    folds 0.23 % and 0.52 %; the own-measurement bank, whose residual is mostly measurement
    noise, moves from 0.26 % / 0.39 % to 0.23 % / 0.26 %.

    Parameters
    ----------
    sur : LocalSurrogate
        The fit on all rows (its scale is kept, so H is in the same coordinates).
    phi, base, target : arrays
        As for :func:`fit_local`.
    fold : (n,) int array
        Each row's fold, 0 .. K - 1 (contiguous time blocks: folds of single rows would
        leave their neighbours, correlated with them, in the fit).
    """
    h = np.empty((phi.shape[0], sur.p))
    keep = sur.keep if sur.keep is not None else np.ones(sur.theta.shape, bool)
    for k in np.unique(fold):
        out = fold == k
        fit = fit_local(phi[~out], base[~out], target[~out], keep)
        h[out] = LocalSurrogate(theta=fit.theta, scale=sur.scale, keep=keep, clip=sur.clip).primary(
            phi[out], base[out], target[out]
        )
    return h


# ------------------------------------------------------------------ the fused TS model
@dataclass(frozen=True)
class FusedSurrogate:
    """The fuzzy-weighted ARMAX model of the whole fuzzy KF (Eq. 10.214).

    theta = consequents (C, L, 7) followed by the rule centres (L, 2): p = 7 C L + 2 L.
    ``scale`` holds the RMS scale of each parameter's gradient (7 C L + 2 L,). ``keep``
    (C, L, 7) marks the consequents the reference identified (:func:`identifiable`; None:
    all): the dropped ones stay 0 and are not tested, so p counts the kept consequents and
    the centres, and the gradient has one column per tested parameter.
    """

    theta: Array  # (C, L, q)
    centres: Array  # (L, 2) [m]
    spread: float  # [m]
    scale: Array  # (7 C L + 2 L,)
    keep: npt.NDArray[np.bool_] | None = None

    @property
    def n_rules(self) -> int:
        return int(self.centres.shape[0])

    @property
    def kept(self) -> npt.NDArray[np.intp] | None:
        """Flat indices of the tested parameters (consequents, then centres); None: all.

        A rule none of whose consequents the reference identified (a cell no ship of the
        reference crossed: the edge cells of a large grid) loses its centre too: its
        gradient is zero on every reference sample, and kept it made the reference's
        primary residuals linearly dependent, so the fused test of the whole grid failed
        to calibrate (seen on 8 x 8).
        """
        if self.keep is None or self.keep.all():
            return None
        seen = self.keep.any(axis=(0, 2))  # (L,): rules with a consequent identified
        centres = self.theta.size + np.arange(self.centres.size).reshape(-1, 2)[seen].ravel()
        return np.concatenate([np.flatnonzero(self.keep), centres])

    @property
    def p(self) -> int:
        kept = self.kept
        return int(self.theta.size + self.centres.size if kept is None else kept.size)

    def _reduced(self, cols: npt.NDArray[np.intp]) -> npt.NDArray[np.intp]:
        return _positions(self.kept, cols)

    def consequent_columns(self, l: int) -> npt.NDArray[np.intp]:
        """Columns (among the tested parameters) of rule ``l``'s consequents."""
        c, nl, q = self.theta.shape
        return self._reduced(np.arange(c * nl * q).reshape(c, nl, q)[:, l, :].ravel())

    def rule_columns(self, l: int) -> npt.NDArray[np.intp]:
        """Columns of rule ``l``'s parameters (its consequents and its centre)."""
        nl = self.n_rules
        cen = self.theta.size + np.arange(2 * nl).reshape(nl, 2)[l]
        return np.concatenate([self.consequent_columns(l), self._reduced(cen)])

    def evaluate(self, phi: Array, base: Array, w: Array) -> tuple[Array, Array]:
        """Rule outputs (n, L, C) and TS output (n, C); phi is (n, L, C, q), base (n, L, C)."""
        ybar = base + np.einsum("nlcq,clq->nlc", phi, self.theta)
        return ybar, np.einsum("nl,nlc->nc", w, ybar)

    def layout(self) -> RuleLayout:
        """Where each rule's local columns (its consequents channel by channel, then its
        centre) sit among the tested parameters (:class:`fdi_service.core.blocks.RuleLayout`)."""
        c, nl, q = self.theta.shape
        k = c * q + 2
        flat = np.empty((nl + 1, k), np.intp)
        cons = np.arange(c * nl * q).reshape(c, nl, q)
        flat[:nl, : c * q] = cons.transpose(1, 0, 2).reshape(nl, c * q)
        flat[:nl, c * q :] = self.theta.size + np.arange(2 * nl).reshape(nl, 2)
        scale = np.ones((nl + 1, k))
        scale[:nl] = self.scale[flat[:nl]]
        kept = self.kept
        p = self.p
        table = np.full((nl + 1, k), p, np.intp)
        table[:nl] = flat[:nl] if kept is None else _position_or(kept, flat[:nl], p)
        return RuleLayout(table=table, scale=scale, p=p)

    def compact_gradient(
        self, phi: Array, base: Array, w: Array, pos: Array, layout: RuleLayout | None = None
    ) -> tuple[Array, Array, npt.NDArray[np.intp]]:
        """TS output (n, C) and its gradient w.r.t. the scaled theta in each ship's own
        rules, (n, C, R, k) over the ships' active rules (n, R) (:mod:`fdi_service.core.blocks`;
        ``layout`` from :meth:`layout`, made if None): Eqs. 10.216 and 10.217, the latter as
        corrected in :func:`fdi_service.core.fusion.output_centre_gradient`.

        Consequent (channel c', rule l, j): w_l phi_{l,c,j} where c' = c, else 0; centre
        (l, d): the factor of ``output_centre_gradient`` times (ybar_{l,c} - y_TS,c).
        """
        lay = self.layout() if layout is None else layout
        n, nl, c, q = phi.shape
        rules = active_rules(w)
        if 2 * rules.shape[1] > nl:
            # a ship has most of the rules (small grids): every ship takes them all, one
            # set (core.blocks), no gathers; a rule that does not weigh it has a zero
            # gradient, as the padding has
            rules = np.broadcast_to(np.arange(nl, dtype=np.intp), (n, nl))
            wr, phr, cen, scale = w, phi, self.centres, lay.scale[:nl]
            ybar = base + np.einsum("nlcq,clq->nlc", phi, self.theta)
        else:
            at = np.minimum(rules, nl - 1)  # the padding reads rule L - 1 and weighs it 0
            rows = np.arange(n)[:, None]
            wr = np.where(rules < nl, w[rows, at], 0.0)  # (n, R)
            phr = phi[rows, at]  # (n, R, C, q)
            theta = self.theta.transpose(1, 0, 2)[at]  # (n, R, C, q)
            ybar = base[rows, at] + np.einsum("nrcq,nrcq->nrc", phr, theta)
            cen, scale = self.centres[at], lay.scale[rules]
        yts = np.einsum("nr,nrc->nc", wr, ybar)
        gc = output_centre_gradient(pos, cen, self.spread, wr)  # (n, R, 2)
        g = np.zeros((n, c, rules.shape[1], c * q + 2))
        wphi = wr[:, :, None, None] * phr  # (n, R, C, q)
        for i in range(c):
            g[:, i, :, i * q : (i + 1) * q] = wphi[:, :, i, :]
            g[:, i, :, c * q :] = gc * (ybar[:, :, i] - yts[:, None, i])[..., None]
        return yts, g / scale[..., None, :, :], rules

    def gradient(self, phi: Array, base: Array, w: Array, pos: Array) -> tuple[Array, Array]:
        """TS output (n, C) and its gradient w.r.t. the scaled theta, (n, C, p): the dense
        rows of :meth:`compact_gradient`."""
        lay = self.layout()
        yts, g, rules = self.compact_gradient(phi, base, w, pos, lay)
        return yts, scatter(g, rules, lay)

    def primary_and_gram(
        self, phi: Array, base: Array, w: Array, pos: Array, target: Array
    ) -> tuple[Array, Array]:
        """The primary residual H (n, p) of Eq. 10.193 with e = y_TS - target, and
        sum_k J_k^T J_k (p, p), in row chunks, each from its compact gradient
        (:mod:`fdi_service.core.blocks`)."""
        n = phi.shape[0]
        lay = self.layout()
        h = np.empty((n, lay.p))
        gram = np.zeros((lay.p, lay.p))
        step = _chunk_rows(phi)
        for a in range(0, n, step):
            b = min(n, a + step)
            yts, g, rules = self.compact_gradient(phi[a:b], base[a:b], w[a:b], pos[a:b], lay)
            hr = np.einsum("nc,ncrk->nrk", yts - target[a:b], g)
            h[a:b] = scatter(hr, rules, lay)
            compact_gram(g, rules, lay, gram)
        return h, gram


def fit_fused(
    phi: Array, base: Array, w: Array, pos: Array, target: Array, centres: Array, spread: float
) -> FusedSurrogate:
    """Least-squares consequents of the TS model with the centres kept nominal (corrections §4).

    Parameters
    ----------
    phi : (n, L, C, 7) array
        Regressors of every rule (zero where a filter does not track the ship).
    base : (n, L, C) array
        Parameter-free part of each rule's prediction [m or rad].
    w : (n, L) array
        Fuzzy weights at the antecedent position [-].
    pos : (n, 2) array
        Antecedent positions [m].
    target : (n, C) array
        The residual target (fused output F or fused measurement Z) [m or rad].
    centres : (L, 2) array
        Nominal rule centres [m].
    spread : float
        Membership spread [m].
    """
    n, nl, c, q = phi.shape
    thetas, keeps = [], []
    for i in range(c):
        a = (w[:, :, None] * phi[:, :, i, :]).reshape(n, nl * q)
        s = _rms_scale(a)
        b = target[:, i] - np.einsum("nl,nl->n", w, base[:, :, i])
        sol, k = _fit_kept(a / s, b, None)
        thetas.append((sol / s).reshape(nl, q))
        keeps.append(k.reshape(nl, q))
    keep = np.stack(keeps)
    provisional = FusedSurrogate(
        theta=np.stack(thetas),
        centres=np.asarray(centres, float),
        spread=float(spread),
        scale=np.ones(c * nl * q + 2 * nl),
    )
    # the RMS of every gradient column, over the samples in chunks (see primary_and_gram)
    lay = provisional.layout()
    sq = np.zeros(provisional.scale.size)
    for i0 in range(0, n, _chunk_rows(phi)):
        sl = slice(i0, min(n, i0 + _chunk_rows(phi)))
        _, g, rules = provisional.compact_gradient(phi[sl], base[sl], w[sl], pos[sl], lay)
        sq += compact_sum(np.einsum("ncrk,ncrk->nrk", g, g), rules, lay)
    scale = _scale_from_mean_square(sq / (n * c))
    return FusedSurrogate(
        theta=provisional.theta,
        centres=provisional.centres,
        spread=provisional.spread,
        scale=scale,
        keep=None if keep.all() else keep,
    )


# ------------------------------------------------------------------ rows of one step
@dataclass(frozen=True)
class FusedRows:
    """The fused model's rows of one step's samples (one per ship), see :func:`fused_rows`."""

    phi: Array  # (m, L, C, 7)
    base: Array  # (m, L, C)
    w: Array  # (m, L)
    pos: Array  # (m, 2)
    target: Array  # (m, C)


def fused_rows(
    hy: Array,
    he: Array,
    hu: Array,
    z: Array,
    valid: npt.NDArray[np.bool_],
    centres: Array,
    spread: float,
    *,
    target: Literal["F", "Z"] = "Z",
    frame: Literal["body", "earth"] = "body",
    basis: Basis = "increments",
    channels: list[int] | None = None,
) -> FusedRows:
    """Regressors, weights and target of the fused model for the samples of one step.

    Parameters
    ----------
    hy, he, hu : (L, m, 5, 3) arrays
        Per local filter and ship: outputs y_pred (heading unwrapped), innovations and
        earth-frame inputs at k-4 ... k [m, rad, N, N m].
    z : (L, m, 3) array
        Each filter's measurement at k (heading unwrapped like y_pred) [m, rad].
    valid : (L, m) bool array
        Which filters contribute a rule to each sample.
    centres : (L, 2) array
        Rule centres [m]; ``spread`` the membership width v [m].
    target : {"F", "Z"}
        Residual target (corrections §3): the fused output at k, or the measurement at k with
        the weights at the previous position (causal).
    frame : {"body", "earth"}
        Frame of regressors and target (:func:`rotate_to_body`).
    basis : {"increments", "levels"}
        AR basis in the earth frame (the body frame always uses increments).
    channels : list of int, optional
        Output channels kept (default all three).
    """
    ch = list(range(3)) if channels is None else channels
    mask = valid.T.astype(float)  # (m, L)
    y_now = hy[:, :, HISTORY, :]
    pos_src = y_now if target == "F" else hy[:, :, HISTORY - 1, :]
    cnt = np.maximum(mask.sum(axis=1, keepdims=True), 1)
    pos = np.einsum("ml,lmd->md", mask, pos_src[:, :, :2]) / cnt
    w = weights(pos, centres, spread, valid.T)
    tgt_src = y_now if target == "F" else z
    if frame == "body":
        # one frame per ship: the fuzzy-weighted (circular) mean of the filters' headings
        psi_c = np.angle(np.einsum("ml,lm->m", w, np.exp(1j * hy[:, :, HISTORY - 1, 2])))
        ref = hy[:, :, HISTORY - 1 : HISTORY, :]
        cos, sin = np.cos(psi_c)[None, :, None], np.sin(psi_c)[None, :, None]
        # the history, u and e at k-1 and the target, turned as one stack (one rotation)
        turn = turned(
            cos,
            sin,
            np.concatenate(
                [
                    hy[:, :, :HISTORY, :] - ref,
                    hu[:, :, HISTORY - 1 : HISTORY, :],
                    he[:, :, HISTORY - 1 : HISTORY, :],
                    (tgt_src - ref[:, :, 0])[:, :, None],
                ],
                axis=2,
            ),
        )
        phi_all, base_all = regressors(
            turn[:, :, :HISTORY], turn[:, :, HISTORY], turn[:, :, HISTORY + 1], "increments"
        )
        tgt_src = turn[:, :, HISTORY + 2]
    else:
        phi_all, base_all = regressors(
            hy[:, :, :HISTORY, :], hu[:, :, HISTORY - 1, :], he[:, :, HISTORY - 1, :], basis
        )
    phi = np.transpose(phi_all, (1, 0, 2, 3))[:, :, ch] * mask[:, :, None, None]
    base = np.transpose(base_all, (1, 0, 2))[:, :, ch] * mask[:, :, None]
    tgt = np.einsum("ml,mlc->mc", w, np.transpose(tgt_src, (1, 0, 2))[:, :, ch])
    return FusedRows(phi, base, w, pos, tgt)
