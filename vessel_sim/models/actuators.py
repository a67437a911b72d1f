"""The ship's actuators (Eq. 10.11) with control allocation and saturation.

tau = T K(U) u with u = [p1, p2, p3, delta1, delta2]: two main propellers (pitch ratios p1,
p2, at +-l_y from the centre line), a bow thruster p3 (l_x ahead of the centre) and two
rudders (angles delta1, delta2, behind the propellers, l_r aft). K(U) holds the force
coefficients; the rudders' lift grows with the square of the speed through the water U
[m/s] (plus the propeller wash, a constant share), so at low speed they do little. The
chapter gives T in R^{3x6} and K in R^{6x6} for five actuators and no coefficient values;
the layout and numbers here are a supply-vessel-sized example (Fossen 2011, Ch. 12), with
the surge thrust limit of about 1.6 MN of docs/corrections.md.

Allocation: weighted least squares, u = W^-1 B^T (B W^-1 B^T)^-1 tau with B = T K(U) (the
pseudo-inverse when W = I), then saturation of every actuator to its limits; the force
actually produced, B u_sat, is what the ship feels, so limits show up in the tracking error.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ActuatorModel:
    """Geometry [m], coefficients [N, N, N per rad at 1 m/s] and limits of the five actuators."""

    l_y: float = 5.0  # main propellers' offset from the centre line
    l_x: float = 30.0  # bow thruster ahead of the centre
    l_r: float = 35.0  # rudders aft of the centre
    k_prop: float = 8.0e5  # thrust of one main propeller at full pitch
    k_thruster: float = 3.0e5
    k_rudder: float = 2.0e5  # lift per rad of one rudder at U = 1 m/s
    wash: float = 0.5  # share of rudder lift from the propeller wash (at any speed)
    limits: tuple[float, ...] = (1.0, 1.0, 1.0, float(np.deg2rad(35)), float(np.deg2rad(35)))
    weights: tuple[float, ...] = field(default=(1.0, 1.0, 2.0, 0.5, 0.5))

    def matrix(self, speed: npt.ArrayLike) -> Array:
        """B = T K(U), shape (..., 3, 5): body forces [N, N, N m] per unit actuator setting."""
        t = np.array(
            [
                [1.0, 1.0, 0.0, 0.0, 0.0],
                [0.0, 0.0, 1.0, 1.0, 1.0],
                [-self.l_y, self.l_y, self.l_x, -self.l_r, -self.l_r],
            ]
        )
        u2 = np.square(np.asarray(speed, float))
        rud = self.k_rudder * (self.wash + u2)
        k = np.zeros((*u2.shape, 5))
        k[..., 0] = k[..., 1] = self.k_prop
        k[..., 2] = self.k_thruster
        k[..., 3] = k[..., 4] = rud
        return np.asarray(t * k[..., None, :])

    def allocate(self, tau: Array, speed: npt.ArrayLike) -> tuple[Array, Array]:
        """Actuator settings (..., 5) for body forces tau (..., 3) at speeds U (...) [m/s],
        and the forces produced (..., 3) after saturation."""
        b = self.matrix(speed)
        w_inv = 1.0 / np.asarray(self.weights)
        bw = b * w_inv  # B W^-1
        gram = bw @ np.swapaxes(b, -1, -2)
        u = np.einsum("...ij,...i->...j", bw, np.linalg.solve(gram, tau[..., None])[..., 0])
        lim = np.asarray(self.limits)
        u_sat = np.clip(u, -lim, lim)
        return u_sat, np.einsum("...ij,...j->...i", b, u_sat)

    def max_surge(self) -> float:
        """Largest surge force [N] (both propellers at full pitch)."""
        return 2 * self.k_prop * self.limits[0]
