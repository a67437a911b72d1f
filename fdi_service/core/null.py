"""The fused global test's null distribution, learned from fault-free windows (beyond 10.5).

The chapter takes the global statistic t = X^T V^-1 X of Eq. 10.200 as chi2(p) under no
fault. With target Z (the measurement) that holds once Cov(X) carries an out-of-sample
variance factor c (the mean of t / dof over the windows after the reference). With target F
(the fused filter's own output) it does not: F's residual is the surrogate's misfit of the
filter, with no sensor noise and a long memory (long-run variance 10-13 times the lag-0
one), so a window of N = 2000 samples holds some 150-200 effective samples for p = 92
parameters, and its t varies from window to window far more than chi2(p) says. Measured on
12 fault-free realisations x 32 windows per path (independent sensors): within one
realisation log(t / dof) has an sd of 0.25-0.28 (chi2(92): 0.15), no skew, excess kurtosis
0.6-0.7 and lag-1 autocorrelation 0.03-0.06 from window to window; the variance factor alone
left 9-10 % false alarms at alpha = 1 %.

:class:`LearnedNull` keeps, over the fault-free windows of the validation and learning
periods, the sums that give both the variance factor c (the mean of r = t / dof) and the
*predictive* null of the next window's log r: with m and s the mean and sd of log r over K
windows, and log r of a new window normal with the same mean and sd,

.. math::  \\frac{\\log r - m}{s \\sqrt{1 + 1/K}} \\sim t_{K-1}

exactly (a prediction interval), so the learning windows' own scatter sets the threshold and
a short learning period widens it. The windows are not quite that: their tails are heavier
than normal and their level drifts over a few windows (eight, N = 2000: lag-1
autocorrelation 0.23, alarms in consecutive windows), which K earlier windows do not show.
The t's dof are therefore capped (``tail_dof``, MonitorConfig.fused_null_dof). Measured on
those realisations, with 8-24 learned windows before each tested one (288 windows per path
and N; alpha = 1 %): no cap 1.7-2.8 % false alarms, cap 15 1.7-2.8 %, cap 10 1.7-2.4 %,
cap 6 0.7-1.4 % (and 3.8-4.5 % at alpha = 5 %). The cap was chosen on these data (which
approximate the service's learning: without its validation windows). Checked afterwards with
the learned state itself (validation windows included; 12 realisations x 32 windows = 384
per cell, N = 500 and 2000, alpha = 1 %):

- independent sensors, seeds the choice had not seen: F 0.000-0.005 (no cap 0.005-0.013),
  Z 0.000-0.003 (no cap 0.003-0.016, scaled chi2 0.008-0.013); at 5 % F 0.013-0.047,
  Z 0.021-0.031. The cap makes the test conservative there;
- one shared sensor: F 0.000-0.005 (no cap 0.000-0.023), Z 0.013-0.018 (no cap 0.021-0.026,
  scaled chi2 0.029-0.049). Only the cap keeps Z near its level there.

A level-alpha test that is conservative where the chi2 form holds is the price of one that
does not over-fire where it fails; ``fused_null = "chi2"`` is the better choice for target Z
when the filters are known to have their own sensors.

The p-value is reported through the chi2(dof) value that has it
(:meth:`LearnedNull.chi2_equivalent`), so threshold and p-value keep their chi2 form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import special

from .quantiles import t_logsf

#: fewest learned windows that define the predictive null (the t distribution has K - 1 dof)
MIN_WINDOWS = 3
_TINY = 1e-300


@dataclass(frozen=True)
class LearnedNull:
    """Sums over the learned fault-free windows' ratios r = t / dof (immutable; :meth:`add`).

    Attributes
    ----------
    count : int
        Windows learned [-].
    total : float
        Sum of r [-].
    log_sum, log_sq : float
        Sums of log r and (log r)^2 [-].
    """

    count: int = 0
    total: float = 0.0
    log_sum: float = 0.0
    log_sq: float = 0.0

    def add(self, ratio: float) -> LearnedNull:
        """These sums with one more window's ratio r = t / dof > 0 [-]."""
        if not ratio > 0 or not np.isfinite(ratio):
            raise ValueError(f"a window's ratio t / dof must be positive and finite, got {ratio}")
        lr = float(np.log(ratio))
        return LearnedNull(
            self.count + 1, self.total + ratio, self.log_sum + lr, self.log_sq + lr * lr
        )

    @property
    def factor(self) -> float:
        """The variance factor c = max(1, mean of r) (never below 1: the learning may widen
        Cov(X), not narrow it)."""
        if self.count <= 0:
            raise ValueError("no validation windows")
        return max(1.0, self.total / self.count)

    @property
    def ready(self) -> bool:
        """Whether enough windows were learned for the predictive null (MIN_WINDOWS)."""
        return self.count >= MIN_WINDOWS

    @property
    def log_mean(self) -> float:
        """m, the mean of log r over the learned windows [-]."""
        return self.log_sum / self.count

    @property
    def log_sd(self) -> float:
        """s, the sd of log r over the learned windows (K - 1 in the denominator; NaN for
        fewer than two) [-]."""
        k = self.count
        if k < 2:
            return float("nan")
        var = (self.log_sq - k * self.log_mean**2) / (k - 1)
        return float(np.sqrt(max(var, 0.0)))

    def log_sf(self, ratio: float, tail_dof: float = np.inf) -> float:
        """log P(R > ratio) for a new fault-free window's R = t / dof, under the predictive
        null of the module docstring: Student t with min(K - 1, ``tail_dof``) dof [-]."""
        if not self.ready:
            raise ValueError(f"the null needs {MIN_WINDOWS} learned windows, has {self.count}")
        if not tail_dof >= 1:
            raise ValueError(f"tail_dof must be >= 1, got {tail_dof}")
        k = self.count
        scale = max(self.log_sd, 1e-12) * np.sqrt(1.0 + 1.0 / k)
        z = (np.log(max(ratio, _TINY)) - self.log_mean) / scale
        return t_logsf(z, min(k - 1, tail_dof))

    def chi2_equivalent(self, ratio: float, dof: int, tail_dof: float = np.inf) -> float:
        """The chi2(dof) value whose p-value is that of ``ratio`` under the learned null.

        Where that p-value underflows (below 1e-300), the chi2 value at 1e-300 times the
        ratio's excess over the learned mean is returned instead: finite, and growing with
        the ratio, so such windows still rank.
        """
        logp = self.log_sf(ratio, tail_dof)
        if logp > np.log(_TINY):
            return float(special.chdtri(dof, np.exp(logp)))
        excess = ratio / np.exp(self.log_mean)
        return float(special.chdtri(dof, _TINY)) * max(excess, 1.0)
