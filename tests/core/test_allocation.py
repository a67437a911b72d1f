"""Weighted Bonferroni levels: the budget, the floor, optimality, the family-wise error."""

import numpy as np
import pytest
from scipy import optimize, special

from fdi_service.core.allocation import filter_levels, power_levels


def _mean_power(levels: np.ndarray, mu: np.ndarray) -> float:
    """Mean power of the two-sided tests (one-sided approximation, as the optimiser's)."""
    return float(special.ndtr(mu - (-special.ndtri(levels / 2))).mean())


def test_levels_spend_the_budget_and_keep_the_floor():
    mu = np.array([4.0, 1.1, 0.2, 0.0, np.nan, 0.3] * 4)
    a = power_levels(mu, 0.005, floor=0.1)
    assert a.sum() == pytest.approx(0.005, rel=1e-12)
    assert np.all(a >= 0.1 * 0.005 / mu.size * (1 - 1e-12))
    # the informative test gets most of the optimised share; the blind ones only the floor
    assert a[0] > 5 * 0.005 / mu.size  # 24 tests: uniform 2.1e-4, this one 1.1e-3
    assert a[3] == pytest.approx(0.1 * 0.005 / mu.size) and a[4] == a[3]


def test_uniform_when_nothing_is_known_or_asked():
    assert np.allclose(power_levels(np.zeros(5), 0.01), 0.002)
    assert np.allclose(power_levels([3.0, 1.0, 0.5], 0.01, floor=1.0), 0.01 / 3)
    assert power_levels(np.zeros(0), 0.01).size == 0
    with pytest.raises(ValueError, match="alpha"):
        power_levels([1.0], 1.5)
    with pytest.raises(ValueError, match="floor"):
        power_levels([1.0], 0.01, floor=0.0)


def test_levels_maximise_the_mean_power():
    """Against a numerical optimum of the same objective over the simplex (3 tests)."""
    mu = np.array([3.5, 2.0, 0.7])
    alpha = 0.01
    a = power_levels(mu, alpha, floor=1e-9)

    def neg(z: np.ndarray) -> float:
        w = np.exp(z) / np.exp(z).sum()
        return -_mean_power(alpha * w, mu)

    best = optimize.minimize(neg, np.zeros(3), method="Nelder-Mead", options={"xatol": 1e-10})
    w = np.exp(best.x) / np.exp(best.x).sum()
    assert _mean_power(a, mu) >= -best.fun - 1e-9
    assert np.allclose(a, alpha * w, rtol=2e-3)
    assert _mean_power(a, mu) > _mean_power(np.full(3, alpha / 3), mu)


def test_family_wise_error_under_no_change():
    """36 chi2(1) tests at the levels: P(any rejects) <= alpha (seeded, 40,000 families)."""
    rng = np.random.default_rng(3)
    mu = np.tile([3.9, 1.1, 0.2, 0.1, 0.05, 0.3, 0.2, 0.1, 0.0], 4)
    alpha = 0.05
    a = power_levels(mu, alpha)
    t = rng.standard_normal((40_000, mu.size)) ** 2
    rate = float(np.mean((t > special.chdtri(1, a)).any(axis=1)))
    # Bonferroni is exact up to the overlaps (P(two reject) ~ alpha^2): rate ~ 0.049
    assert rate <= alpha + 3 * np.sqrt(alpha * (1 - alpha) / t.shape[0])
    assert rate > alpha - 0.01


def test_filter_levels_sum_to_alpha_and_give_a_filter_without_a_design_the_median() -> None:
    mu = np.array([1.0, 4.0, np.nan, 3.0])
    lv = filter_levels(mu, 0.01, power=True)
    assert lv.sum() == pytest.approx(0.01)
    # the NaN filter is treated as the median shift (3.0): the same level as filter 3
    assert lv[2] == pytest.approx(lv[3]) and not np.allclose(lv, 0.0025)
    assert filter_levels(mu, 0.01, power=False) == pytest.approx([0.0025] * 4)
    assert filter_levels(np.full(3, np.nan), 0.03, power=True) == pytest.approx([0.01] * 3)
    assert filter_levels(np.zeros(0), 0.01, power=True).size == 0
