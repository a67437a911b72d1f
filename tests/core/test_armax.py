"""The exact ARMAX form of a Kalman predictor reproduces the predictor."""

import numpy as np
from numpy.testing import assert_allclose
from scipy import signal

from fdi_service.core.armax import exact_armax, markov_parameters, steady_state_gain


def _system(rng):
    n, nu, ny = 4, 2, 2
    a = rng.standard_normal((n, n))
    a *= 0.9 / max(abs(np.linalg.eigvals(a)))
    b = rng.standard_normal((n, nu))
    c = rng.standard_normal((ny, n))
    q, r = np.eye(n) * 0.1, np.eye(ny)
    return a, b, c, steady_state_gain(a, c, q, r)


def test_difference_equation_equals_state_space(rng):
    a, b, c, k = _system(rng)
    f = exact_armax(a, b, c, k)
    steps = 60
    u = rng.standard_normal((steps, 2))
    e = rng.standard_normal((steps, 2))
    x = np.zeros(4)
    y = np.zeros((steps, 2))
    for t in range(steps):
        y[t] = c @ x
        x = a @ x + b @ u[t] + a @ k @ e[t]
    # D(q) y = N_u(q) u + N_e(q) e, zero initial conditions
    y_tf = np.zeros_like(y)
    for i in range(2):
        for j in range(2):
            y_tf[:, i] += signal.lfilter(f.num_u[i, j], f.den, u[:, j])
            y_tf[:, i] += signal.lfilter(f.num_e[i, j], f.den, e[:, j])
    assert_allclose(y_tf, y, atol=1e-9)


def test_leading_coefficients_are_markov_parameters(rng):
    a, b, c, k = _system(rng)
    f = exact_armax(a, b, c, k)
    cb, cak = markov_parameters(a, b, c, k)
    assert_allclose(f.input_gain, cb, atol=1e-12)
    assert_allclose(f.innovation_gain, cak, atol=1e-12)
    assert_allclose(np.poly(a), f.den, atol=1e-12)


def test_numerators_equal_scipy_ss2tf(rng):
    a, b, c, k = _system(rng)
    f = exact_armax(a, b, c, k)
    g = np.concatenate([b, a @ k], axis=1)
    for j in range(g.shape[1]):
        num, den = signal.ss2tf(a, g, c, np.zeros((2, g.shape[1])), input=j)
        assert_allclose(f.den, den, atol=1e-12)
        got = f.num_u[:, j] if j < b.shape[1] else f.num_e[:, j - b.shape[1]]
        assert_allclose(got, num, atol=1e-12)
