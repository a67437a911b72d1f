"""fdi_service.core.quantiles gives scipy.stats' values to the bit (the service does without
scipy.stats; the tests may import it)."""

import numpy as np
import pytest
from scipy import stats

from fdi_service.core.quantiles import chi2_ppf, t_logsf


@pytest.mark.parametrize("q", [0.0, 1e-12, 0.05, 0.5, 0.9, 0.95, 0.99, 0.999, 1 - 1e-12, 1.0])
def test_chi2_ppf_is_scipy_stats(q):
    for dof in [*range(1, 300), 0.5, 2.5, 1e4]:
        assert chi2_ppf(q, dof) == float(stats.chi2.ppf(q, dof)), (q, dof)


def test_t_logsf_is_scipy_stats():
    rng = np.random.default_rng(7)
    zs = np.concatenate(
        [rng.normal(0, 3, 400), rng.uniform(-60, 60, 400), [0.0, -0.0, 1e-300, -1e-300, 1e3, -1e3]]
    )
    for dof in [1, 2, 3, 4.5, 5, 6, 9, 15, 31, 100, 1e3, 1e6]:
        for z in zs:
            want = float(stats.t.logsf(z, dof))
            assert t_logsf(float(z), dof) == want, (z, dof)
    assert t_logsf(np.inf, 5) == float(stats.t.logsf(np.inf, 5)) == -np.inf
