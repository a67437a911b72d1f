"""Test results of the core (:class:`~fdi_service.core.lsa.ChiSquareResult`) as report
fields, and a filter's health from a window's report."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

import numpy as np
from scipy import special

from ..core.lsa import ChiSquareResult
from ..schema import Diagnosis, FilterHealth, FilterStatus, FilterTestResult, TestResult

__all__ = [
    "chi2_logsf",
    "filter_health",
    "filter_result",
    "log_pvalue",
    "result",
    "result_fields",
]
R = TypeVar("R", bound=FilterTestResult)


def result_fields(r: ChiSquareResult) -> dict[str, float | int | bool]:
    """The report fields of a chi-square result."""
    return dict(
        statistic=r.statistic,
        dof=r.dof,
        threshold=r.threshold,
        p_value=r.pvalue,
        alpha=r.alpha,
        exceeded=r.exceeded,
    )


def result(r: ChiSquareResult) -> TestResult:
    return TestResult.model_validate(result_fields(r))


def filter_result(r: ChiSquareResult, filter_id: int) -> FilterTestResult:
    return FilterTestResult.model_validate({**result_fields(r), "filter_id": filter_id})


def log_pvalue(r: TestResult) -> float:
    """log P(chi2 > t): ranks tests whose p-values underflow to 0."""
    return chi2_logsf(r.statistic, r.dof)


def chi2_logsf(x: float, dof: int) -> float:
    """log P(chi2(dof) > x), finite where the p-value underflows.

    Below ~1e-300 it uses the asymptotic series of the upper incomplete gamma function,
    log Gamma(a, y) = (a - 1) log y - y + log(1 + (a-1)/y + (a-1)(a-2)/y^2) - log Gamma(a)
    with a = dof / 2, y = x / 2 (relative error O(a^3 / y^3): y > 690 there, so it ranks
    tests correctly, where scipy.stats.chi2.logsf returns -inf and would tie them).
    """
    q = float(special.chdtrc(dof, x))
    if q > 1e-300:
        return float(np.log(q))
    a, y = 0.5 * dof, 0.5 * x
    series = 1.0 + (a - 1) / y + (a - 1) * (a - 2) / (y * y)
    return float((a - 1) * np.log(y) - y + np.log(series) - special.gammaln(a))


def filter_health(
    fleet: str,
    l: int,
    status: FilterStatus,
    centre: tuple[float, float],
    d: Diagnosis | None,
    note: str | None = None,
) -> FilterHealth:
    """Filter l's status and its statistics in window report ``d`` (None: none yet);
    ``centre`` its cell's centre [m]; ``note`` why it is unmonitored, or what is held."""

    def pick(results: Sequence[R]) -> R | None:
        return next((r for r in results if r.filter_id == l), None)

    return FilterHealth(
        fleet=fleet,
        filter_id=l,
        status=status,
        cell_centre=centre,
        window_index=None if d is None else d.window_index,
        window_end=None if d is None else d.window_end,
        bank=None if d is None else pick(d.bank),
        bank_global=None if d is None else pick(d.bank_global),
        sensitivity=None if d is None else pick(d.sensitivity),
        minmax=None if d is None else pick(d.minmax),
        physical=[] if d is None else [p for p in d.physical if p.filter_id == l],
        tuning=None if d is None else pick(d.tuning),
        sensor=None if d is None else pick(d.sensor),
        note=note,
    )
