"""The 3-DOF surface vessel of Eqs. 10.12-10.17 in the earth frame, vectorised over ships.

State x = [x, y, psi, x_dot, y_dot, psi_dot] (positions [m], heading [rad], earth-frame rates
[m/s, rad/s]); input u = tau* + d, the earth-frame force and moment [N, N, N m] (Eq. 10.13).
With nu = R^T eta_dot the body velocity, the model M nu_dot + D nu = R^T u (Eq. 10.12) reads

.. math::

    \\ddot\\eta = R M^{-1} (R^T u - D R^T \\dot\\eta) + \\dot\\psi (-\\dot y, \\dot x, 0)^T,

which is J eta_ddot + (C + F) eta_dot = u with J = R M R^T, C = R M dR^T/dt, F = R D R^T
(Eq. 10.14; docs/corrections.md lists the corrected entries of J, C, F, e.g. C22's sign).
M and D are
as in Fossen's 3-DOF model: M = [[m11,0,0],[0,m22,m23],[0,m23,m33]],
D = [[d11,0,0],[0,d22,d23],[0,d32,d33]]; D need not be symmetric.

Batched shapes: x (..., 6), u (..., 3), m_inv and d (..., 3, 3) broadcast against them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from ..schema import PHYSICAL_PARAMETERS

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ShipParameters:
    """Inertia [kg, kg m] and linear damping [kg/s, kg m/s, kg m^2/s] of a 3-DOF ship."""

    m11: float
    m22: float
    m23: float
    m33: float
    d11: float
    d22: float
    d23: float
    d32: float
    d33: float

    def mass_matrix(self) -> Array:
        return np.array([[self.m11, 0, 0], [0, self.m22, self.m23], [0, self.m23, self.m33]])

    def damping_matrix(self) -> Array:
        return np.array([[self.d11, 0, 0], [0, self.d22, self.d23], [0, self.d32, self.d33]])

    def model_matrices(self) -> tuple[Array, Array]:
        """M^-1 and D, what the dynamics functions take."""
        return np.asarray(np.linalg.inv(self.mass_matrix()), float), self.damping_matrix()

    def as_dict(self) -> dict[str, float]:
        return {p: float(getattr(self, p)) for p in PHYSICAL_PARAMETERS}

    def changed(self, param: str, relative: float) -> ShipParameters:
        """A copy with ``param`` multiplied by ``1 + relative``."""
        if param not in PHYSICAL_PARAMETERS:
            raise ValueError(f"unknown parameter {param!r}; choose from {PHYSICAL_PARAMETERS}")
        value: float = getattr(self, param)
        return replace(self, **{param: value * (1.0 + relative)})


#: Supply vessel, L = 76.2 m (Fossen, Sagatun & Sorensen 1996); valid below about 2 m/s.
SUPPLY_VESSEL = ShipParameters(
    m11=6.764e6,
    m22=1.134e7,
    m23=-3.402e7,
    m33=4.452e9,
    d11=7.707e4,
    d22=2.547e5,
    d23=-2.034e6,
    d32=-6.726e5,
    d33=3.850e8,
)
#: CyberShip II model ship (1:70).
CYBERSHIP_II = ShipParameters(
    m11=25.8,
    m22=33.8,
    m23=1.0115,
    m33=2.76,
    d11=2.0,
    d22=7.0,
    d23=0.1,
    d32=0.1,
    d33=0.5,
)


def rotation(psi: Array) -> Array:
    """R(psi), body to earth, shape (..., 3, 3)."""
    c, s = np.cos(psi), np.sin(psi)
    r = np.zeros((*np.shape(psi), 3, 3))
    r[..., 0, 0] = c
    r[..., 0, 1] = -s
    r[..., 1, 0] = s
    r[..., 1, 1] = c
    r[..., 2, 2] = 1.0
    return r


def _rotation_derivative(psi: Array) -> Array:
    c, s = np.cos(psi), np.sin(psi)
    r = np.zeros((*np.shape(psi), 3, 3))
    r[..., 0, 0] = -s
    r[..., 0, 1] = -c
    r[..., 1, 0] = c
    r[..., 1, 1] = -s
    return r


def _mv(a: Array, v: Array) -> Array:
    return np.einsum("...ij,...j->...i", a, v)


def _tmv(a: Array, v: Array) -> Array:
    return np.einsum("...ji,...j->...i", a, v)


def dynamics(x: Array, u: Array, m_inv: Array, d: Array) -> Array:
    """Continuous-time state derivative dx/dt, shape (..., 6)."""
    if m_inv.ndim == 2 and d.ndim == 2:
        return _dynamics_shared(x, u, m_inv, d)
    eta_dot = x[..., 3:6]
    r = rotation(x[..., 2])
    body = _mv(m_inv, _tmv(r, u) - _mv(d, _tmv(r, eta_dot)))
    acc = _mv(r, body)
    acc[..., 0] -= x[..., 5] * x[..., 4]
    acc[..., 1] += x[..., 5] * x[..., 3]
    return np.concatenate([eta_dot, acc], axis=-1)


def _dynamics_shared(x: Array, u: Array, m_inv: Array, d: Array) -> Array:
    """:func:`dynamics` for one model shared by all states (particles): elementwise rotations
    and one matrix product instead of stacked 3x3 products -- the same arithmetic."""
    c, s = np.cos(x[..., 2]), np.sin(x[..., 2])
    xd, yd, r = x[..., 3], x[..., 4], x[..., 5]
    u = np.broadcast_to(u, (*x.shape[:-1], 3))
    ub, vb = c * u[..., 0] + s * u[..., 1], -s * u[..., 0] + c * u[..., 1]
    nub, nvb = c * xd + s * yd, -s * xd + c * yd
    f = np.stack([ub, vb, u[..., 2]], axis=-1) - np.stack([nub, nvb, r], axis=-1) @ d.T
    a = f @ m_inv.T
    out = np.empty(x.shape)
    out[..., 0:3] = x[..., 3:6]
    out[..., 3] = c * a[..., 0] - s * a[..., 1] - r * yd
    out[..., 4] = s * a[..., 0] + c * a[..., 1] + r * xd
    out[..., 5] = a[..., 2]
    return out


def jacobian(x: Array, u: Array, m_inv: Array, d: Array) -> Array:
    """d(dynamics)/dx, shape (..., 6, 6); checked against finite differences in the tests."""
    psi, eta_dot = x[..., 2], x[..., 3:6]
    r = rotation(psi)
    dr = _rotation_derivative(psi)
    body = _mv(m_inv, _tmv(r, u) - _mv(d, _tmv(r, eta_dot)))
    dpsi = _mv(dr, body) + _mv(r, _mv(m_inv, _tmv(dr, u) - _mv(d, _tmv(dr, eta_dot))))
    rmd = r @ m_inv @ d
    dvel = -np.einsum("...ij,...kj->...ik", rmd, r)
    xd, yd, rr = x[..., 3], x[..., 4], x[..., 5]
    dvel[..., 0, 1] -= rr
    dvel[..., 0, 2] -= yd
    dvel[..., 1, 0] += rr
    dvel[..., 1, 2] += xd
    a = np.zeros((*x.shape[:-1], 6, 6))
    a[..., 0:3, 3:6] = np.eye(3)
    a[..., 3:6, 2] = dpsi
    a[..., 3:6, 3:6] = dvel
    return a


def rk4(
    f: Callable[[Array], Array],
    x: Array,
    dt: float,
    jac: Callable[[Array], Array] | None = None,
) -> tuple[Array, Array | None]:
    """One classical Runge-Kutta step of dx/dt = f(x) (input held by the caller's f).

    With ``jac`` (df/dx) also returns the exact Jacobian of this discrete map with respect
    to x, by the chain rule through the four stages (the EKF transition matrix).
    """
    h = dt
    k1 = f(x)
    x2 = x + 0.5 * h * k1
    k2 = f(x2)
    x3 = x + 0.5 * h * k2
    k3 = f(x3)
    x4 = x + h * k3
    k4 = f(x4)
    xn = x + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    if jac is None:
        return xn, None
    eye = np.eye(x.shape[-1])
    j1 = jac(x)
    j2 = jac(x2) @ (eye + 0.5 * h * j1)
    j3 = jac(x3) @ (eye + 0.5 * h * j2)
    j4 = jac(x4) @ (eye + h * j3)
    return xn, eye + (h / 6.0) * (j1 + 2 * j2 + 2 * j3 + j4)


def rk4_step(
    x: Array, u: Array, m_inv: Array, d: Array, dt: float, *, with_jacobian: bool = False
) -> tuple[Array, Array | None]:
    """One RK4 step of the ship with zero-order-held input (:func:`rk4`); the exact Jacobian
    of the step if asked."""
    return rk4(
        lambda y: dynamics(y, u, m_inv, d),
        x,
        dt,
        (lambda y: jacobian(y, u, m_inv, d)) if with_jacobian else None,
    )


def wrap_angle(a: Array) -> Array:
    """Wrap to (-pi, pi] [rad]."""
    return np.asarray(np.pi - np.mod(np.pi - a, 2 * np.pi))
