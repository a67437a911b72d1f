"""Reference paths: circle, figure-eight and complex curve (Section 10.2.8), per ship.

Each path is a sum of sinusoids in x and y, so all derivatives are analytic. The reference
heading is the direction of the reference velocity, psi_d = atan2(y_dot, x_dot), with

.. math::

    \\dot\\psi_d = \\frac{\\dot x \\ddot y - \\dot y \\ddot x}{\\dot x^2 + \\dot y^2}, \\qquad
    \\ddot\\psi_d = \\frac{(\\dot x \\dddot y - \\dot y \\dddot x)(\\dot x^2 + \\dot y^2)
        - (\\dot x \\ddot y - \\dot y \\ddot x) \\, 2(\\dot x \\ddot x + \\dot y \\ddot y)}
        {(\\dot x^2 + \\dot y^2)^2}.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]
PathKind = Literal["circle", "eight", "complex"]
PATHS: tuple[str, ...] = ("circle", "eight", "complex")


@dataclass(frozen=True)
class HarmonicPaths:
    """x_d(t) = cx + sum_k ax_k sin(wx_k t + px_k), same in y; arrays (n_ships, K).

    Amplitudes [m], angular frequencies [rad/s], phases [rad], centres [m].
    """

    centre: Array  # (n, 2)
    ax: Array
    wx: Array
    px: Array
    ay: Array
    wy: Array
    py: Array

    @property
    def n(self) -> int:
        return int(self.centre.shape[0])

    @staticmethod
    def _derivs(a: Array, w: Array, p: Array, t: float, order: int = 3) -> Array:
        """Derivatives 0..order of sum_k a sin(w t + p): (order + 1, n)."""
        return np.stack(
            [np.sum(a * w**k * np.sin(w * t + p + k * np.pi / 2), axis=1) for k in range(order + 1)]
        )

    def flat_outputs(self, t: float, order: int = 4) -> Array:
        """The position and its derivatives 0..order at t, (order + 1, n, 2) [m, m/s, ...]:
        the flat outputs that flatness-based and H-infinity tracking of the USV need."""
        dx = self._derivs(self.ax, self.wx, self.px, t, order)
        dy = self._derivs(self.ay, self.wy, self.py, t, order)
        out = np.stack([dx, dy], axis=-1)
        out[0] += self.centre
        return out

    def pose(self, t: float) -> tuple[Array, Array, Array]:
        """Reference eta_d, eta_d_dot, eta_d_ddot at time t [s], each (n, 3)."""
        dx = self._derivs(self.ax, self.wx, self.px, t)
        dy = self._derivs(self.ay, self.wy, self.py, t)
        x0, x1, x2, x3 = dx
        y0, y1, y2, y3 = dy
        sp2 = np.maximum(x1 * x1 + y1 * y1, 1e-12)
        num = x1 * y2 - y1 * x2
        psi = np.arctan2(y1, x1)
        psi_d = num / sp2
        psi_dd = ((x1 * y3 - y1 * x3) * sp2 - num * 2 * (x1 * x2 + y1 * y2)) / sp2**2
        eta = np.stack([self.centre[:, 0] + x0, self.centre[:, 1] + y0, psi], axis=1)
        return eta, np.stack([x1, y1, psi_d], axis=1), np.stack([x2, y2, psi_dd], axis=1)


def make_paths(
    kind: str,
    n_ships: int,
    *,
    centre: tuple[float, float],
    size: float,
    speed: tuple[float, float] = (1.0, 1.8),
    rng: np.random.Generator,
) -> HarmonicPaths:
    """Paths of one kind for ``n_ships`` ships spread over an area.

    Every ship's path is centred near ``centre`` and spans about ``size`` [m] so that it
    crosses every cell of a grid of that extent; phases, scale and speed differ per ship.

    Parameters
    ----------
    kind : {"circle", "eight", "complex"}
    n_ships : int
    centre : (float, float)
        Centre of the area [m].
    size : float
        Half-extent of the paths [m].
    speed : (float, float)
        Range of the ships' typical speeds [m/s].
    rng : numpy Generator
    """
    n = n_ships
    scale = size * rng.uniform(0.75, 1.0, n)
    v = rng.uniform(*speed, n)
    ph = rng.uniform(0, 2 * np.pi, n)
    sense = rng.choice([-1.0, 1.0], n)
    c = np.asarray(centre, float) + rng.uniform(-0.08, 0.08, (n, 2)) * size
    if kind == "circle":
        w = sense * v / scale
        return HarmonicPaths(
            c,
            scale[:, None],
            w[:, None],
            (ph + np.pi / 2)[:, None],
            scale[:, None],
            w[:, None],
            ph[:, None],
        )
    if kind == "eight":
        # x = A sin(wt), y = (A/2) sin(2wt): peak speed w A sqrt(2)
        w = sense * v / (scale * np.sqrt(2.0))
        return HarmonicPaths(
            c,
            scale[:, None],
            w[:, None],
            ph[:, None],
            0.5 * scale[:, None],
            2 * w[:, None],
            2 * ph[:, None],
        )
    if kind == "complex":
        w = sense * v / (1.3 * scale)
        return HarmonicPaths(
            c,
            np.stack([0.8 * scale, 0.2 * scale], 1),
            np.stack([w, 3 * w], 1),
            np.stack([ph + np.pi / 2, 2 * ph], 1),
            np.stack([0.7 * scale, 0.25 * scale], 1),
            np.stack([w, 2 * w], 1),
            np.stack([ph, 3 * ph + 1.0], 1),
        )
    raise ValueError(f"unknown path {kind!r}; choose from {PATHS}")


# ------------------------------------------------------------------ hovercraft / USV paths
@dataclass(frozen=True)
class FlatPath:
    """A flat-output path p(t) = p0 + v t + sum_k A_k sin(w_k t + phi_k) per axis [m].

    ``harmonics`` holds (axis, A [m], w [rad/s], phi [rad]) terms; every derivative is
    analytic, as flatness-based and H-infinity tracking need p, p', ..., p^(4).
    """

    name: str
    p0: tuple[float, float]
    v: tuple[float, float]
    harmonics: tuple[tuple[int, float, float, float], ...]

    def derivatives(self, t: float, order: int = 4) -> tuple[Array, ...]:
        """(p, p', ..., p^(order)) at t, each (2,)."""
        out = [np.array(self.p0, float) + np.array(self.v, float) * t]
        out += [np.array(self.v, float) if k == 1 else np.zeros(2) for k in range(1, order + 1)]
        for axis, amp, w, phi in self.harmonics:
            for k in range(order + 1):
                out[k][axis] += amp * w**k * np.sin(w * t + phi + k * np.pi / 2)
        return tuple(out)


#: the five reference paths of the hovercraft / USV tests (Figs. 10.36-10.40, 10.42-10.51;
#: the chapter does not give them analytically): circle, figure-eight, a sinusoidal transit,
#: a Lissajous 3:2 curve and a meander with two frequencies, model-ship scale [m]
HOVERCRAFT_PATHS: tuple[FlatPath, ...] = (
    FlatPath("circle", (0.0, 0.0), (0.0, 0.0), ((0, 5.0, 0.1, np.pi / 2), (1, 5.0, 0.1, 0.0))),
    FlatPath("eight", (0.0, 0.0), (0.0, 0.0), ((0, 5.0, 0.05, 0.0), (1, 2.5, 0.1, 0.0))),
    FlatPath("transit", (0.0, 0.0), (0.4, 0.0), ((1, 2.0, 0.1, 0.0),)),
    FlatPath("lissajous", (0.0, 0.0), (0.0, 0.0), ((0, 4.0, 0.06, 0.0), (1, 3.0, 0.09, 0.5))),
    FlatPath(
        "meander",
        (0.0, 0.0),
        (0.3, 0.1),
        ((1, 1.5, 0.08, 0.0), (1, 0.5, 0.2, 1.0), (0, 0.5, 0.12, 0.3)),
    ),
)
