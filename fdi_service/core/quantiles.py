"""Two distribution functions of :mod:`scipy.stats`, from :mod:`scipy.special` alone.

Importing ``scipy.stats`` adds some 40 MB to the service's resident set (issue 7 took it
out; the noise twins, the sensor test and the learned null brought it back). These are the
formulas ``scipy.stats`` itself evaluates (scipy 1.17: ``chi2_gen._ppf`` and the generic
``rv_continuous._logsf`` over ``t_gen``'s cdf and sf), so the results are the same to the
bit; ``tests/test_quantiles.py`` compares them.
"""

from __future__ import annotations

import numpy as np
from scipy import special

__all__ = ["chi2_ppf", "t_logsf"]


def chi2_ppf(q: float, dof: float) -> float:
    """The chi2(``dof``) quantile of probability ``q``, ``scipy.stats.chi2.ppf(q, dof)`` [-].

    Parameters
    ----------
    q : float
        Lower-tail probability, in [0, 1] [-].
    dof : float
        Degrees of freedom, > 0 [-].
    """
    return float(2.0 * special.gammaincinv(dof / 2.0, q))


def t_logsf(z: float, dof: float) -> float:
    """log P(T > z) for Student's t with ``dof`` degrees of freedom,
    ``scipy.stats.t.logsf(z, dof)`` [-].

    Above the median (0) the log of the survival function, below it log1p of minus the
    cdf, so that neither tail loses its digits.

    Parameters
    ----------
    z : float
        The point [-].
    dof : float
        Degrees of freedom, > 0 [-].
    """
    with np.errstate(divide="ignore"):
        if z > 0.0:
            return float(np.log(special.stdtr(dof, -z)))
        return float(np.log1p(-special.stdtr(dof, z)))
