"""Which noise scaling explains a change of a filter's tuning scores (beyond the chapter).

The tuning test (:mod:`fdi_service.monitor.families.tuning`) measures the shift of four
scores of a filter's innovations -- log NIS, lag-1 cosine, log det S, long-lag cosine --
from its reference period. Its noise twins (:mod:`fdi_service.models.noise_twins`) run the
filter's model on the same measurements with Q or R times k on a log grid of factors;
:func:`fit_noise` finds the kind and factor whose predicted shift is nearest the observed
one. Pure numpy and scipy.

"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import interpolate

from .quantiles import chi2_ppf

__all__ = ["MODEL_ERROR", "NOISE_KINDS", "PROFILE", "NoiseFit", "fit_noise", "misfit_bound"]

Array = npt.NDArray[np.float64]
#: the noise kinds, in the twins' order: the process noise Q, the measurement noise R
NOISE_KINDS = ("q_scale", "r_scale")
#: the model-error floor of each score's predicted mean: log NIS, lag-1 cosine, log det S
#: per channel, long-lag cosine [-]
MODEL_ERROR = 0.01
#: the index of log det S among the scores (its floor is per channel)
LOGDET = 2
#: the profile interval: misfit within chi2_1(0.95) of the best
PROFILE = chi2_ppf(0.95, 1)
#: points per factor of 2 of the fit's dense grid in log k
_DENSITY = 100


def misfit_bound(p: int) -> float:
    """A misfit above this (chi2_{p-1}, 0.999: p scores, one factor fitted) means no single
    factor explains the shift."""
    return chi2_ppf(0.999, p - 1)


@dataclass(frozen=True)
class NoiseFit:
    """Which noise scaling explains a window's shift of the tuning scores, and by how much.

    ``kind`` is None where no single factor of Q or R explains it (``note`` says why);
    ``factor`` and ``factor_ci`` (95 %) are the best kind's, ``statistic`` its misfit
    (chi2 with p - 1 dof where the kind is right, p scores), ``other`` the other kind's misfit.
    """

    kind: str | None
    factor: float
    factor_ci: tuple[float, float]
    statistic: float
    other: float
    note: str | None


def fit_noise(
    shift: Array,
    cov: Array,
    factors: Array,
    twin_means: Array,
    reference: Array | None = None,
    m: int = 3,
) -> NoiseFit:
    """Fit the observed shift of the tuning scores with the twins' predicted shifts.

    Parameters
    ----------
    shift : (p,) array
        The window's mean scores minus the reference's [-, -, log of m^2 per channel, -].
    cov : (p, p) array
        The covariance of ``shift`` (the test's V / n).
    factors : (F,) array
        The twins' factors other than 1, increasing [-].
    twin_means : (1 + 2 F, p) array
        Each twin's mean scores over the window: the nominal, then Q times each factor, then
        R times each factor.
    reference : (p,) array, optional
        The nominal twin's mean scores over the reference period: the predicted shift of
        Q or R times k is then twin k's window mean minus it, which carries the change of
        the traffic (and of the tracks' transients) from the reference to the window along;
        without it, the nominal twin's window mean.
    m : int
        The filter's outputs (the model-error floor of log det S is per channel).

    Returns
    -------
    NoiseFit
        Per kind, g(k) is interpolated in log k between the grid's nodes (shape-preserving
        cubic, PCHIP: with the twin contrasts the shift is known to ~1 %, and a linear
        interpolation between x8 and x16 read a tenfold Q as x9.8, 9.6-9.9) and the
        misfit (shift - g)^T C^-1 (shift - g) minimised over k, C = cov plus a floor of
        :data:`MODEL_ERROR` per score (the twins predict a filter's mean scores to about 1 %:
        a score that the traffic hardly moves, such as log det S of alike ships, must not
        weigh without bound); the kind with the smaller misfit is named when it fits
        (misfit <= :func:`misfit_bound`) and the other does worse by :data:`PROFILE` or more. The
        interval: the k whose misfit is within :data:`PROFILE` of the best (a
        profile-likelihood interval), clipped to the grid.
    """
    g0 = twin_means[0] if reference is None else reference
    f = factors.size
    nodes_x = np.log2(np.sort(np.append(factors, 1.0)))
    below = int(np.searchsorted(factors, 1.0))
    dense = np.linspace(nodes_x[0], nodes_x[-1], int((nodes_x[-1] - nodes_x[0]) * _DENSITY) + 1)
    p = shift.size
    scale = np.ones(p)
    scale[LOGDET::4] = m * m  # the scores, then (with p = 8) their contrasts
    floor = MODEL_ERROR**2 * scale
    bound = misfit_bound(p)
    inv = np.linalg.inv(cov + np.diag(floor))
    best: list[tuple[float, float, tuple[float, float]]] = []
    for j in range(len(NOISE_KINDS)):
        g = twin_means[1 + j * f : 1 + (j + 1) * f] - g0  # (F, p)
        nodes = np.concatenate([g[:below], (twin_means[0] - g0)[None], g[below:]])
        curve = interpolate.PchipInterpolator(nodes_x, nodes, axis=0)(dense)
        d = shift[None, :] - curve
        mis = np.einsum("ki,ij,kj->k", d, inv, d)
        i0 = int(np.argmin(mis))
        inside = mis <= mis[i0] + PROFILE
        lo = i0
        while lo > 0 and inside[lo - 1]:
            lo -= 1
        hi = i0
        while hi < dense.size - 1 and inside[hi + 1]:
            hi += 1
        best.append((float(mis[i0]), 2.0 ** dense[i0], (2.0 ** dense[lo], 2.0 ** dense[hi])))
    order = sorted(range(len(best)), key=lambda j: best[j][0])
    b, o = best[order[0]], best[order[1]]
    note = None
    if b[2][0] <= 1.0 <= b[2][1]:
        note = "consistent with the reference's tuning (factor 1 inside the interval)"
    elif b[0] > bound:
        note = f"no single factor of Q or R explains the change (misfit {b[0]:.1f} > {bound:.1f})"
    elif o[0] - b[0] < PROFILE:
        note = (
            f"Q and R fit alike (misfits {best[0][0]:.1f}, {best[1][0]:.1f}): the traffic does "
            "not tell them apart"
        )
    kind = None if note else NOISE_KINDS[order[0]]
    return NoiseFit(kind, b[1], b[2], b[0], o[0], note)
