"""The body-frame bank model's regressors (section 10.5, the local filters' own-output
ARMAX written in each filter's predicted heading), and the rotation into the body frame the
fused rows share. Split from :mod:`fdi_service.core.surrogate`, which fits the models on
them. Pure numpy."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

__all__ = ["BODY_REGRESSORS", "N_BODY", "body_regressors", "rotate_to_body", "turned"]

Array = npt.NDArray[np.float64]

N_BODY = 28
#: the names of the body-frame bank model's regressors (body_regressors): increments beta,
#: inputs u and innovations e at k-1, k-2 (surge, sway, yaw), then the turning-frame terms
BODY_REGRESSORS: tuple[str, ...] = (
    *(
        f"{v}_{a}"
        for v in ("beta1", "beta2", "u1", "u2", "e1", "e2")
        for a in ("surge", "sway", "yaw")
    ),
    "yaw1*sway1",
    "-yaw1*surge1",
    "surge1*e1_yaw",
    "sway1*e1_yaw",
    "surge1*e2_yaw",
    "sway1*e2_yaw",
    "yaw1*u1_surge",
    "yaw1*u1_sway",
    "yaw1*e1_surge",
    "yaw1*e1_sway",
)


def rotate_to_body(psi: Array, v: Array) -> Array:
    """R(psi)^T v for the plane part of (..., 3) vectors (heading component unchanged).

    Why the fused model is by default written in the body frame: the local filters' dynamics
    are time-invariant in the ship's body frame but their earth-frame coefficients turn with
    the heading (m11 != m22, d11/m11 != d22/m22), so a constant-coefficient earth-frame ARMAX
    (the chapter's, Eq. 10.177) leaves a slowly varying deterministic residual. Summed over a
    window of N samples it grows like N, not sqrt(N), and swamps the test: on the
    figure-eight the earth-frame fused global statistic ran at 10-50 times its chi-square
    threshold with no fault. Rotating increments, inputs and innovations into the ship's
    heading first keeps the chapter's structure (7 consequents per rule and channel) and
    removes that residual. ``psi`` [rad] broadcasts against ``v[..., 0]``.
    """
    return turned(np.cos(psi), np.sin(psi), v)


def turned(c: Array, s: Array, v: Array) -> Array:
    """:func:`rotate_to_body` with the heading's cosine ``c`` and sine ``s`` given (one pair
    serves every vector of a heading: the trigonometry was a third of the rotations' cost)."""
    out = v.copy()
    out[..., 0] = c * v[..., 0] + s * v[..., 1]
    out[..., 1] = -s * v[..., 0] + c * v[..., 1]
    return out


#: the heading each vector of body_regressors' stack is turned into, as an index of its
#: cosines (0, 1, 2: the headings at k-3, k-2, k-1)
_HEADING_OF = np.array([2, 1, 0, 2, 1, 2, 1])


def body_regressors(hy: Array, he: Array, hu: Array, z: Array | None = None) -> tuple[Array, Array]:
    """Regressors and target of a local filter's own-output model in its body frame.

    The local KF of the ship (Eqs. 10.161-10.162) is linear and time-invariant in the body
    frame (M nu_dot + D nu = R^T u); in the earth frame its coefficients turn with the heading,
    which a constant-coefficient ARMAX cannot follow (a deterministic residual some 100 times
    larger than the effect of a 1 % parameter change). So the bank model works on the output
    increments rotated into the filter's own predicted heading:

    .. math::

        \\beta(j) = R(\\hat\\psi(j-1))^T (\\hat y(j) - \\hat y(j-1)),

    predicting beta(k) (surge, sway, yaw increments) from beta(k-1), beta(k-2), the body-frame
    inputs R^T u*(k-1), R^T u*(k-2), the body-frame innovations at k-1, k-2 (18 linear terms:
    the exact ARMAX of a 2nd-order channel with innovation feedback, Eq. 10.168) and 10
    bilinear terms of the turning frame (yaw increment times plane increment, input and
    innovation; plane increment times heading innovation): 28 regressors shared by the three
    outputs. The bilinear terms cut the fault-free residual of the sway channel by 3.7x and
    of surge by 1.4x on the figure-eight.

    Parameters
    ----------
    hy, he, hu : (..., 5, 3) arrays
        Outputs y_pred, innovations and earth-frame inputs at k-4 ... k [m, rad, N, N m].
    z : (..., 3) array, optional
        Measurement at k (unwrapped heading); if given, the target is the measured increment.

    Returns
    -------
    phi : (..., 3, 28) array
    target : (..., 3) array
    """
    k = 4
    cos, sin = np.cos(hy[..., 1:k, 2]), np.sin(hy[..., 1:k, 2])  # the headings at k-3 .. k-1
    # the seven vectors, each turned into the heading of its sample, as one stack (one
    # rotation instead of seven: at a few ships a step, numpy's per-call cost dominated):
    # beta(k) (or the measured increment), beta(k-1) and beta(k-2), where
    # beta(j) = R(psi(j-1))^T (y(j) - y(j-1)); u and e at k-1 and k-2
    d = np.diff(hy, axis=-2)  # d[..., j - 1] = y(j) - y(j-1)
    first = d[..., k - 1, :] if z is None else z - hy[..., k - 1, :]
    vs = np.concatenate(
        [
            first[..., None, :],
            d[..., [k - 2, k - 3], :],
            hu[..., [k - 1, k - 2], :],
            he[..., [k - 1, k - 2], :],
        ],
        axis=-2,
    )
    r = turned(cos[..., _HEADING_OF], sin[..., _HEADING_OF], vs)
    target = r[..., 0, :]
    b1, e1, e2 = r[..., 1, :], r[..., 5, :], r[..., 6, :]
    u1 = r[..., 3, :]
    r1 = b1[..., 2:3]
    # the frame turns: by the yaw increment between samples, and by the heading correction
    # K eps_psi of the measurement update (the filter moves along its posterior heading)
    turn = np.concatenate(
        [
            r1 * b1[..., 1:2],
            -r1 * b1[..., 0:1],
            b1[..., 0:2] * e1[..., 2:3],
            b1[..., 0:2] * e2[..., 2:3],
            r1 * u1[..., 0:2],
            r1 * e1[..., 0:2],
        ],
        axis=-1,
    )
    lead = r.shape[:-2]
    reg = np.concatenate([r[..., 1:, :].reshape(*lead, 18), turn], axis=-1)
    phi = np.repeat(reg[..., None, :], 3, axis=-2)  # the same regressors for each output
    return phi, target
