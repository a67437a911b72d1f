"""Weighted Bonferroni: a family's alpha spent where the tests have power (beyond the chapter).

A family of m one-degree-of-freedom tests, each X_j / sqrt(V_jj) ~ N(mu_j, 1) under the
alternative it is built for, is tested at the levels alpha_j with sum_j alpha_j = alpha:
the family-wise error stays <= alpha for *any* levels fixed without looking at the X_j
(Bonferroni's inequality). Uniform levels alpha / m waste the budget on tests that cannot
fire: with these tracks the innovations carry almost no information on d22 or m11, yet
the physical-parameter test gave 2 of its 9 parameters per filter the same share as d11.

The levels here maximise the mean power sum_j Phi(mu_j - z(alpha_j / 2)) of the two-sided
tests at the design shifts mu_j (Rubin, Dudoit and van der Laan, "A method to increase the
power of multiple testing procedures through sample splitting", Stat. Appl. Genet. Mol.
Biol. 5 (2006); Roeder and Wasserman, "Genome-wide significance levels and weighted
hypothesis testing", Stat. Sci. 24 (2009)): the Lagrange condition gives

.. math::  \\alpha_j / 2 = \\bar\\Phi\\left(\\mu_j / 2 + c / \\mu_j\\right),

c set by sum_j alpha_j = alpha (the sum falls monotonically in c). A share ``floor`` of the
budget is spread uniformly, so every test keeps a level of at least floor alpha / m and a
large change of a parameter that the design deems invisible is still caught.

The shifts must not depend on the tested X: the monitor takes them from the window's
sensitivity matrix and covariance (functions of the twins' sensitivities, i.e. of the
traffic, not of the innovations being tested), so the levels are fixed given the traffic and
the family-wise error holds conditionally on it.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy import optimize, special

Array = npt.NDArray[np.float64]


def power_levels(mu: npt.ArrayLike, alpha: float, floor: float = 0.1) -> Array:
    """Levels alpha_j (sum alpha) that maximise the mean power at the shifts ``mu``.

    Parameters
    ----------
    mu : array
        Expected standardised shift |E X_j| / sqrt(V_jj) of each test at the design
        alternative [-]; non-finite or non-positive entries are tests without power.
    alpha : float
        The family's level [-], 0 < alpha < 1.
    floor : float
        Share of ``alpha`` spread uniformly over the tests [-], 0 < floor <= 1 (1 gives
        plain Bonferroni).

    Returns
    -------
    array, the shape of ``mu``
        Each test's level [-]; they sum to ``alpha``.
    """
    m = np.asarray(mu, float)
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must lie in (0, 1), got {alpha}")
    if not 0 < floor <= 1:
        raise ValueError(f"floor must lie in (0, 1], got {floor}")
    n = m.size
    if n == 0:
        return np.zeros_like(m)
    uniform = np.full(m.shape, alpha / n)
    live = np.isfinite(m) & (m > 0)
    if floor == 1 or not live.any():
        return uniform
    mu_l = m[live]
    half = 0.5 * (1 - floor) * alpha  # the optimised budget, alpha_j / 2 summed

    def excess(c: float) -> float:
        return float(special.ndtr(-(mu_l / 2 + c / mu_l)).sum() - half)

    # excess falls from n_live - half (c -> -inf) to -half (c -> +inf); bracket the root
    lo, hi = -1.0, 1.0
    while excess(lo) < 0:
        lo *= 2
    while excess(hi) > 0:
        hi *= 2
    c = optimize.brentq(excess, lo, hi, xtol=1e-12, rtol=1e-12)
    opt = np.zeros(m.shape)
    opt[live] = 2 * special.ndtr(-(mu_l / 2 + c / mu_l))
    # the brentq tolerance leaves the sum within ~1e-12 of its target; renormalise exactly
    opt *= (1 - floor) * alpha / opt.sum()
    return np.asarray(floor * uniform + opt)


def filter_levels(mu: npt.ArrayLike, alpha: float, power: bool, floor: float = 0.1) -> Array:
    """The levels of one family's per-filter tests, summing to ``alpha``.

    Parameters
    ----------
    mu : (L,) array
        Each tested filter's standardised shift at the family's design alternative,
        sqrt(lambda) of its noncentrality [-]; a non-finite entry (a filter the design
        cannot be evaluated for, e.g. a kind without noise twins) takes the median of the
        finite ones, so it is neither favoured nor starved.
    alpha : float
        The family's level spent on these filters [-].
    power : bool
        Weighted by power (:func:`power_levels`), else uniform (alpha / L).
    floor : float
        :func:`power_levels`' uniform share [-].

    Returns
    -------
    (L,) array
        Each filter's level [-]. The levels are valid (the family-wise error <= alpha) when
        ``mu`` does not depend on the tested statistics: the callers take it from the
        window's sensitivities and the reference's covariance (the traffic), as the
        physical test's levels.
    """
    m = np.asarray(mu, float)
    if not power or m.size == 0:
        return np.full(m.shape, alpha / max(m.size, 1))
    finite = np.isfinite(m)
    if not finite.any():
        return np.full(m.shape, alpha / m.size)
    m = np.where(finite, m, float(np.median(m[finite])))
    return power_levels(m, alpha, floor)
