"""Flatness-based control of the hovercraft with dynamic extension (Eqs. 10.84-10.104).

The flat outputs are the position (x, y). With the surge input extended by two integrators,
z1 = tau_u, z2 = tau_u' (Eq. 10.85), the third derivatives of the outputs are functions of
the extended state z = [x, y, psi, u, v, r, z1, z2]:

.. math::

    x^{(3)} = z_2 c - z_1 s r + \\beta(-u r - \\beta v) s + \\beta v c r, \\qquad
    y^{(3)} = z_2 s + z_1 c r + \\beta(u r + \\beta v) c + \\beta v s r

(c = cos psi, s = sin psi), and the fourth derivatives are affine in the new inputs
[tau_u'', tau_r]: [x^(4); y^(4)] = f~(z) + M~(z) [tau_u''; tau_r] (Eq. 10.103). f~ and M~ are
obtained here by the chain rule from the gradients of x^(3), y^(3) written out below (the
entries of M~ equal the corrections' L_g L_f^3 terms; which notes the chapter's sign slips in the
y channel). det M~ = tau_u + beta u: the control is singular where it vanishes, so the
controller keeps S = z1 + beta u above ``s_min`` and starts from the tau_u that makes
S(0) = |p_d'' + beta p_d'| > 0 (Eq. 10.82).

Control (Eq. 10.104): nu = p_d^(4) - K3 e^(3) - K2 e'' - K1 e' - K0 e with the gains of
(s + lambda)^4, and [tau_u''; tau_r] = M~^-1 (nu - f~).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


class SingularControl(ValueError):
    """S = tau_u + beta u fell below its guard: M~ is (nearly) singular."""


def output_derivatives(z: Array, beta: float) -> tuple[Array, Array, Array]:
    """p', p'' and p^(3) (each (2,)) of the flat outputs from the extended state (8,)."""
    psi, u, v, r, z1, z2 = z[2], z[3], z[4], z[5], z[6], z[7]
    c, s = np.cos(psi), np.sin(psi)
    d1 = np.array([u * c - v * s, u * s + v * c])
    d2 = np.array([z1 * c + beta * v * s, z1 * s - beta * v * c])
    d3 = np.array(
        [
            z2 * c - z1 * s * r + beta * (-u * r - beta * v) * s + beta * v * c * r,
            z2 * s + z1 * c * r + beta * (u * r + beta * v) * c + beta * v * s * r,
        ]
    )
    return d1, d2, d3


def fourth_derivative_map(z: Array, beta: float) -> tuple[Array, Array]:
    """f~ (2,) and M~ (2, 2) of [x^(4); y^(4)] = f~ + M~ [tau_u''; tau_r]."""
    psi, u, v, r, z1, z2 = z[2], z[3], z[4], z[5], z[6], z[7]
    c, s = np.cos(psi), np.sin(psi)
    # gradients of x^(3), y^(3) w.r.t. (psi, u, v, r, z1, z2)
    gx = np.array(
        [
            -z2 * s - z1 * c * r + beta * (-u * r - beta * v) * c - beta * v * s * r,
            -beta * r * s,
            -(beta**2) * s + beta * c * r,
            -z1 * s - beta * u * s + beta * v * c,
            -s * r,
            c,
        ]
    )
    gy = np.array(
        [
            z2 * c - z1 * s * r - beta * (u * r + beta * v) * s + beta * v * c * r,
            beta * r * c,
            beta**2 * c + beta * s * r,
            z1 * c + beta * u * c + beta * v * s,
            c * r,
            s,
        ]
    )
    # drift of (psi, u, v, r, z1, z2): r, v r + z1, -u r - beta v, 0, z2, 0
    drift = np.array([r, v * r + z1, -u * r - beta * v, 0.0, z2, 0.0])
    f = np.array([gx @ drift, gy @ drift])
    m = np.array([[gx[5], gx[3]], [gy[5], gy[3]]])  # inputs enter z2' and r'
    return f, m


@dataclass
class FlatnessController:
    """Dynamic-extension flatness control of the hovercraft (module docstring).

    beta : the model's sway damping [1/s]; lam : closed-loop pole [1/s]; s_min : guard on
    S = tau_u + beta u [m/s^2].
    """

    beta: float
    lam: float = 0.5
    s_min: float = 1e-3
    z: Array = field(default_factory=lambda: np.zeros(2))  # [tau_u, tau_u'] (the extension)
    nu_applied: Array = field(default_factory=lambda: np.zeros(2))

    def start(self, x: Array, dp_d: Array, ddp_d: Array) -> None:
        """Safe start (Eq. 10.82): tau_u(0) with S(0) = |p_d'' + beta p_d'| > 0."""
        a = ddp_d + self.beta * dp_d
        self.z = np.array([float(np.hypot(*a)) - self.beta * x[3], 0.0])

    @property
    def gains(self) -> Array:
        lam = self.lam
        return np.array([lam**4, 4 * lam**3, 6 * lam**2, 4 * lam])  # K0 .. K3

    def control(
        self,
        x: Array,
        ref: tuple[Array, Array, Array, Array, Array],
        dt: float,
        d_hat: Array | None = None,
    ) -> Array:
        """[tau_u, tau_r] for the state x (6,) and the reference p_d ... p_d^(4) (each (2,)).

        ``d_hat`` (2,): estimated disturbances on x^(4), y^(4) (vessel_sim.filters.dfnkf),
        subtracted from nu. Advances the extension's integrators over ``dt`` [s]; the flat
        input commanded (nu - d_hat) is kept in ``nu_applied`` for the observer.
        """
        z = np.concatenate([x, self.z])
        sing = z[6] + self.beta * z[3]
        if sing < self.s_min:
            raise SingularControl(f"S = tau_u + beta u = {sing:.3g} <= {self.s_min:g}")
        d1, d2, d3 = output_derivatives(z, self.beta)
        p, dp, ddp, dddp, d4p = ref
        k0, k1, k2, k3 = self.gains
        nu = d4p - k3 * (d3 - dddp) - k2 * (d2 - ddp) - k1 * (d1 - dp) - k0 * (x[:2] - p)
        if d_hat is not None:
            nu = nu - d_hat
        self.nu_applied = nu
        f, m = fourth_derivative_map(z, self.beta)
        a, tau_r = np.linalg.solve(m, nu - f)
        tau_u = self.z[0]
        self.z = np.array([self.z[0] + dt * self.z[1] + 0.5 * dt * dt * a, self.z[1] + dt * a])
        return np.array([tau_u, tau_r])
