"""The fused global test's learned null (core.null)."""

import numpy as np
import pytest
from scipy import stats

from fdi_service.core.null import MIN_WINDOWS, LearnedNull


def _learned(ratios):
    n = LearnedNull()
    for r in ratios:
        n = n.add(float(r))
    return n


def test_sums_give_the_factor_and_the_log_moments():
    r = np.array([0.8, 1.3, 1.9, 1.1])
    n = _learned(r)
    assert n.count == 4 and n.factor == pytest.approx(r.mean())
    assert n.log_mean == pytest.approx(np.log(r).mean())
    assert n.log_sd == pytest.approx(np.log(r).std(ddof=1))
    assert np.isnan(_learned([1.2]).log_sd)
    # the factor never narrows Cov(X)
    assert _learned([0.6, 0.9]).factor == 1.0
    assert LearnedNull(2, 2.6).factor == 1.3
    with pytest.raises(ValueError, match="no validation windows"):
        _ = LearnedNull().factor


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_a_ratio_must_be_positive_and_finite(bad):
    with pytest.raises(ValueError, match="positive and finite"):
        LearnedNull().add(bad)


def test_the_null_needs_a_few_windows():
    n = _learned([1.0, 1.2])
    assert not n.ready and MIN_WINDOWS == 3
    with pytest.raises(ValueError, match="needs 3"):
        n.log_sf(1.0)
    assert n.add(1.1).ready


def test_p_value_is_the_student_t_prediction_interval():
    r = np.array([1.4, 1.1, 2.0, 1.6, 1.2, 1.8])
    n = _learned(r)
    lr = np.log(r)
    z = (np.log(2.5) - lr.mean()) / (lr.std(ddof=1) * np.sqrt(1 + 1 / r.size))
    assert np.exp(n.log_sf(2.5)) == pytest.approx(stats.t.sf(z, r.size - 1))
    # reported through the chi2(dof) value with that p-value
    t = n.chi2_equivalent(2.5, 92)
    assert stats.chi2.sf(t, 92) == pytest.approx(np.exp(n.log_sf(2.5)), rel=1e-9)
    # growing with the ratio far into the t tail
    assert n.chi2_equivalent(1e12, 92) > n.chi2_equivalent(1e9, 92) > t
    # finite, and still growing, where the p-value underflows (many tightly spread windows)
    tight = _learned(1.0 + 0.01 * np.sin(np.arange(300)))
    assert tight.log_sf(1e3) < np.log(1e-300)
    far, farther = tight.chi2_equivalent(1e3, 92), tight.chi2_equivalent(1e4, 92)
    assert np.isfinite(farther) and farther > far >= stats.chi2.isf(1e-300, 92) * (1 - 1e-9)


def test_predictive_null_holds_its_level_on_lognormal_windows():
    """Seeded Monte Carlo: K = 8 learned windows of a log-normal t / dof whose sd is twice
    the chi2(92) one, then a new window; 20,000 repetitions. At alpha = 1 % and 5 % the
    rejection rate must lie in the binomial 99.9 % band (+-3.3 sd: 0.0023 and 0.0051); the
    variance factor with chi2(92) on the same windows is far over its level."""
    rng = np.random.default_rng(20261213)
    reps, k, dof = 20_000, 8, 92
    logs = rng.normal(0.3, 0.28, size=(reps, k + 1))
    p_emp = np.empty(reps)
    p_chi = np.empty(reps)
    for i in range(reps):
        n = _learned(np.exp(logs[i, :k]))
        new = float(np.exp(logs[i, k]))
        p_emp[i] = np.exp(n.log_sf(new))
        p_chi[i] = stats.chi2.sf(new * dof / n.factor, dof)
    for alpha in (0.01, 0.05):
        rate = float(np.mean(p_emp < alpha))
        band = 3.3 * np.sqrt(alpha * (1 - alpha) / reps)
        assert abs(rate - alpha) < band, (alpha, rate)
        assert np.mean(p_chi < alpha) > 2 * alpha
