"""Cross-filter contrasts: row alignment, control weights, the contrast, the step-down sets."""

import numpy as np
import pytest

from fdi_service.core.contrast import (
    common_rows,
    contrast,
    contrast_sets,
    control_weights,
    filter_covariances,
)
from fdi_service.core.errors import CalibrationError


def test_common_rows_aligns_filters_by_key():
    keys = [np.array([5, 1, 3, 9]), np.array([3, 9, 5, 7]), np.array([9, 5, 3])]
    common, index = common_rows(keys)
    assert common.tolist() == [3, 5, 9]
    for k, ix in zip(keys, index, strict=True):
        assert k[ix].tolist() == [3, 5, 9]


def _common_mode(rng, n_steps, ships, common_share):
    """Four filters' scores (P = 2): a slow common part (AR(1), 0.98) plus white noise."""
    n = n_steps * ships
    step = np.repeat(np.arange(n_steps), ships)
    track = np.tile(np.arange(ships), n_steps)
    slow = np.zeros((n_steps, ships, 2))
    e = rng.standard_normal((n_steps, ships, 2))
    for k in range(1, n_steps):
        slow[k] = 0.98 * slow[k - 1] + np.sqrt(1 - 0.98**2) * e[k]
    c = np.sqrt(common_share) * slow.reshape(n, 2)
    h = [c + np.sqrt(1 - common_share) * rng.standard_normal((n, 2)) for _ in range(4)]
    return h, track, step


def test_control_weights_remove_the_common_part():
    rng = np.random.default_rng(1)
    h, track, step = _common_mode(rng, 3000, 4, 0.3)
    beta = control_weights(filter_covariances(h, track, step, 100.0), 0, [1, 2, 3])
    # exchangeable filters: equal weights near rho / (1 + 2 rho) for the window-level rho
    assert np.allclose(beta, beta.mean(axis=0), atol=0.05)
    assert np.all((beta > 0.2) & (beta < 0.4))
    r = contrast(h[0], np.stack(h[1:]), beta)
    # window sums over 100 steps: the contrast's variance is a fraction of the own score's
    sums = lambda a: a.reshape(30, 100, 4, 2).sum(axis=(1, 2))  # noqa: E731
    assert sums(r).var(axis=0).max() < 0.5 * sums(h[0]).var(axis=0).min()


def test_contrast_of_sums_equals_sum_of_contrasts():
    rng = np.random.default_rng(2)
    own, ctrl = rng.standard_normal((50, 3)), rng.standard_normal((2, 50, 3))
    beta = rng.standard_normal((2, 3))
    assert np.allclose(
        contrast(own, ctrl, beta).sum(axis=0), contrast(own.sum(0), ctrl.sum(1), beta)
    )


def test_copies_of_one_filter_are_refused():
    rng = np.random.default_rng(3)
    h, track, step = _common_mode(rng, 400, 2, 0.3)
    with pytest.raises(CalibrationError, match="copies"):
        control_weights(filter_covariances([h[0], h[0], h[0]], track, step, 20.0), 0, [1, 2])


def test_step_down_sets():
    sets = contrast_sets([0, 1, 2, 3])
    assert (0, None, [1, 2, 3]) in sets and (0, 2, [1, 3]) in sets
    assert len(sets) == 4 + 4 * 3
    assert all(len(c) == 1 for _, e, c in contrast_sets([0, 1, 2]) if e is not None)
