"""Chi-square calibration of the LSA tests on synthetic Gaussian primary residuals.

Tolerances follow from the sample size: with R windows, the mean of a chi2(p) statistic has
standard error sqrt(2p / R) and a false-alarm rate a has binomial standard error
sqrt(a (1 - a) / R); checks are at 4 standard errors.
"""

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy import stats

from fdi_service.core.errors import CalibrationError
from fdi_service.core.lags import (
    autocorrelation,
    choose_lag_depth,
    lag_products,
    lagged_covariance,
    window_covariance,
)
from fdi_service.core.lsa import (
    LocalTests,
    between_tracks,
    calibrate,
    calibrate_window_lags,
    cap_tracks,
    chi2_result,
    hotelling_equivalent,
    information_shares,
    window_own_covariance,
    window_statistics,
)
from fdi_service.core.refcov import make_pd


def _ar1(rng, n, p, rho, chol):
    e = rng.standard_normal((n, p)) @ chol.T
    h = np.empty_like(e)
    h[0] = e[0] / np.sqrt(1 - rho**2)
    for k in range(1, n):
        h[k] = rho * h[k - 1] + e[k]
    return h


@pytest.mark.parametrize("rho", [0.0, 0.5])
def test_global_test_is_chi2_calibrated(rng, rho):
    p, n_ref, n_win, reps = 6, 40_000, 2_000, 400
    a = rng.normal(size=(p, p))
    chol = np.linalg.cholesky(a @ a.T + p * np.eye(p))
    m = a @ a.T / p + np.eye(p)
    tracks = 8
    href = np.concatenate([_ar1(rng, n_ref // tracks, p, rho, chol) for _ in range(tracks)])
    track = np.repeat(np.arange(tracks), n_ref // tracks)
    step = np.tile(np.arange(n_ref // tracks), tracks)
    cal = calibrate(href, m * n_ref, track, step)
    if rho > 0:
        assert cal.lag_depth >= 8, cal.lag_reason
    ts = []
    for _ in range(reps):
        hw = np.concatenate([_ar1(rng, n_win // tracks, p, rho, chol) for _ in range(tracks)])
        x, tests = LocalTests.for_window(cal, hw.sum(axis=0), m * n_win, n_win)
        ts.append(tests.global_test(x, 0.05).statistic)
    ts = np.array(ts)
    assert abs(ts.mean() - p) < 4 * np.sqrt(2 * p / reps)
    fa = np.mean(ts > stats.chi2.isf(0.05, p))
    assert abs(fa - 0.05) < 4 * np.sqrt(0.05 * 0.95 / reps)


def test_square_m_gives_mahalanobis(rng):
    p = 5
    a = rng.normal(size=(p, p))
    v = a @ a.T + np.eye(p)
    m = rng.normal(size=(p, p))
    x = rng.normal(size=p)
    t = LocalTests(v, m).global_test(x, 0.01)
    assert_allclose(t.statistic, x @ np.linalg.solve(v, x))
    assert t.dof == p


def test_minmax_and_sensitivity_identities(rng):
    p = 8
    a = rng.normal(size=(p, p))
    v = a @ a.T + np.eye(p)
    m = rng.normal(size=(p, 6))  # 6 parameters
    x = rng.normal(size=p)
    tests = LocalTests(v, m)
    phi, psi = np.array([0, 2, 3]), np.array([1, 4, 5])
    t = tests.global_test(x, 0.01).statistic
    t_psi = tests.sensitivity_test(x, psi, 0.01).statistic
    t_phi = tests.sensitivity_test(x, phi, 0.01).statistic
    tau_phi = tests.minmax_test(x, phi, 0.01).statistic
    assert_allclose(t, t_psi + tau_phi)  # projection onto col(M) splits orthogonally
    assert t_phi <= t + 1e-12
    # the chapter's formulas (Eqs. 10.200, 10.203, 10.209-10.212, corrected)
    vi = np.linalg.inv(v)
    f = m.T @ vi @ m
    assert_allclose(t, x @ vi @ m @ np.linalg.solve(f, m.T @ vi @ x))
    mp = m[:, phi]
    assert_allclose(t_phi, x @ vi @ mp @ np.linalg.solve(mp.T @ vi @ mp, mp.T @ vi @ x))
    fpp, fps, fss = f[np.ix_(phi, phi)], f[np.ix_(phi, psi)], f[np.ix_(psi, psi)]
    y = m.T @ vi @ x
    xs = y[phi] - fps @ np.linalg.solve(fss, y[psi])
    fs = fpp - fps @ np.linalg.solve(fss, fps.T)
    assert_allclose(tau_phi, xs @ np.linalg.solve(fs, xs))


def test_threshold_is_quantile_not_mean():
    r = chi2_result(50.0, 40, 0.05)
    assert_allclose(r.threshold, 55.758, atol=1e-3)  # corrections §7: not "threshold = p"
    assert not r.exceeded


def test_window_covariance_includes_reference_estimation(rng):
    p, n_ref, n = 3, 1000, 500
    h = rng.normal(size=(n_ref, p))
    cal = calibrate(h, np.eye(p) * n_ref, np.zeros(n_ref, np.int64), np.arange(n_ref))
    _, v, _ = window_statistics(cal, np.zeros(p), np.eye(p) * n, n)
    assert_allclose(v, cal.s * (1 + n / n_ref))


def test_per_window_lengths_equal_a_calibration_for_that_length(rng):
    """With samples_per_step, a window of T steps gets the S a calibration for T would give:
    the configured T's and a four times longer window's (the benchmark's N = 2000 on an
    N = 500 calibration)."""
    tracks, steps, p, lag = 4, 3000, 3, 40
    h = np.concatenate([_ar1(rng, steps, p, 0.9, np.eye(p)) for _ in range(tracks)])
    track = np.repeat(np.arange(tracks), steps).astype(np.int64)
    step = np.tile(np.arange(steps), tracks).astype(np.int64)
    gram = np.eye(p) * h.shape[0]
    kw = dict(lag_depth=lag, window_steps=30.0)
    cal = calibrate(h, gram, track, step, samples_per_step=float(tracks), **kw)
    for t_w in (30.0, 120.0):
        n = int(t_w * tracks)
        fixed = calibrate(h, gram, track, step, lag_depth=lag, window_steps=t_w)
        _, v, _ = window_statistics(cal, np.zeros(p), gram * n / h.shape[0], n)
        _, v_fixed, _ = window_statistics(fixed, np.zeros(p), gram * n / h.shape[0], n)
        assert_allclose(v, v_fixed, rtol=1e-10)
        assert_allclose(cal.s_long, fixed.s_long, rtol=1e-10)  # long-run S from the lags too
    # a long window's variance is larger for a positively correlated residual
    assert cal.s[0, 0] < window_covariance(cal.gammas, 120.0)[0, 0]


def test_lag_depth_zero_for_white_noise(rng):
    h = rng.normal(size=(20_000, 4))
    lag, _ = choose_lag_depth(h, np.zeros(20_000, np.int64), np.arange(20_000))
    assert lag <= 3


def _loop_lagged(h, track, step, lag_depth):
    """Eq. 10.199 (corrected) by brute force over pairs: the reference for the FFT form."""
    s = h.T @ h / h.shape[0]
    auto = np.zeros((lag_depth + 1, h.shape[1]))
    auto[0] = np.mean(h * h, axis=0)
    for m in range(1, lag_depth + 1):
        pairs = [
            (i, j)
            for i in range(h.shape[0])
            for j in range(h.shape[0])
            if track[i] == track[j] and step[j] - step[i] == m
        ]
        if not pairs:
            continue
        a, b = np.array(pairs).T
        g = h[a].T @ h[b] / a.size
        s += g + g.T
        auto[m] = np.mean(h[a] * h[b], axis=0)
    return s, auto / auto[0]


def test_fft_lag_sums_equal_brute_force(rng):
    # three tracks with gaps, shuffled order, lags beyond some tracks' length
    track = np.repeat([5, 1, 9], [40, 25, 3])
    step = np.concatenate([np.arange(40) * 1, np.r_[np.arange(10), np.arange(15, 30)], [7, 8, 10]])
    h = rng.standard_normal((track.size, 3))
    h[1:] += 0.6 * h[:-1]
    order = rng.permutation(track.size)
    h, track, step = h[order], track[order], step[order]
    for lag in (0, 1, 4, 12):
        s_ref, rho_ref = _loop_lagged(h, track, step, lag)
        np.testing.assert_allclose(lagged_covariance(h, track, step, lag), s_ref, atol=1e-12)
        np.testing.assert_allclose(autocorrelation(h, track, step, lag), rho_ref, atol=1e-12)


def test_marginal_test_uses_only_its_block_of_v(rng):
    p = 5
    a = rng.standard_normal((p, p))
    v = a @ a.T + p * np.eye(p)
    m = rng.standard_normal((p, p))
    x = rng.standard_normal(p)
    t = LocalTests(v, m)
    full = t.marginal_test(x, np.arange(p), 0.01)
    assert_allclose(full.statistic, x @ np.linalg.solve(v, x), rtol=1e-10)
    assert full.dof == p
    for j in range(p):
        assert_allclose(t.marginal_test(x, [j], 0.01).statistic, x[j] ** 2 / v[j, j], rtol=1e-10)
    sub = [1, 3]
    want = x[sub] @ np.linalg.solve(v[np.ix_(sub, sub)], x[sub])
    assert_allclose(t.marginal_test(x, sub, 0.01).statistic, want, rtol=1e-10)


def test_lag_products_equal_brute_force_and_give_the_tapered_sums(rng):
    track = np.repeat([5, 1, 9], [40, 25, 3])
    step = np.concatenate([np.arange(40), np.r_[np.arange(10), np.arange(15, 30)], [7, 8, 10]])
    h = rng.standard_normal((track.size, 3))
    h[1:] += 0.6 * h[:-1]
    order = rng.permutation(track.size)
    h, track, step = h[order], track[order], step[order]
    g = lag_products(h, track, step, 12)
    for m in (0, 1, 7):
        a, b = np.array(
            [
                (i, j)
                for i in range(h.shape[0])
                for j in range(h.shape[0])
                if track[i] == track[j] and step[j] - step[i] == m
            ]
        ).T
        np.testing.assert_allclose(g[m], h[a].T @ h[b] / a.size, atol=1e-12)
    # up to 8 lags the products are direct, beyond by FFT: the two agree
    np.testing.assert_allclose(lag_products(h, track, step, 4), g[:5], atol=1e-12)
    for t in (1.0, 5.0, 12.5, 40.0):  # T beyond the lags kept: truncated at 12
        lags = min(12, int(np.ceil(t)) - 1)
        np.testing.assert_allclose(
            window_covariance(g, t),
            lagged_covariance(h, track, step, lags, window_steps=t),
            atol=1e-12,
        )


def test_window_lags_calibrate_a_residual_whose_lags_cancel(rng):
    """MA(1) with coefficient -0.9: lag 0 says 1.81, a window of T steps 0.01 + 1.8 / T.

    The data-driven lag depth sees a white-looking series and keeps the lag-0 variance; the
    window lags give each window's variance, for any T, from one calibration -- down to the
    share of the lag-0 variance that the estimate resolves (sqrt(2 M / 3 n) / 0.15 = 0.19).
    """
    e = rng.standard_normal(40_001)
    h = (e[1:] - 0.9 * e[:-1])[:, None]
    n = h.shape[0]
    track, step = np.zeros(n, np.int64), np.arange(n)
    cal = calibrate_window_lags(h, np.eye(1) * n, track, step, max_lag=50, samples_per_step=1.0)
    assert cal.floor == pytest.approx(np.sqrt(100 / (3 * n)) / 0.15)
    floor = cal.floor * cal.gammas[0, 0, 0]
    for t in (4, 40):
        _, v, _ = window_statistics(cal, np.zeros(1), np.eye(1) * t, t)
        exact = 0.01 + 2 * 0.9 / t  # Var(sum of T) / T for the MA(1)
        s = h[: n // t * t, 0].reshape(-1, t).sum(axis=1)
        assert s.var() / t == pytest.approx(exact, rel=0.1)
        # T = 4: resolved (0.46); T = 40: 0.055, below the floor 0.35, so the floor
        assert v[0, 0] == pytest.approx(max(exact, floor) + t / n * floor, rel=0.1)


def test_window_own_covariance_holds_the_level_where_the_window_traffic_differs(rng):
    """A least-squares model y = J theta + e with white e whose size depends on the regressors,
    theta fitted on the reference: windows whose regressors are distributed unlike the
    reference's (half the parameters three times as excited: a cell holding more of the
    ships) keep the global test's level with the window's own S, not with the reference's."""
    p, n_ref, n_win, reps, alpha = 6, 20_000, 1_000, 600, 0.05
    theta = rng.normal(size=p)

    def rows(n, boost):
        j = rng.standard_normal((n, p))
        j[:, : p // 2] *= boost
        return j, j @ theta + (0.5 + 0.3 * np.abs(j[:, 0])) * rng.standard_normal(n)

    jr, yr = rows(n_ref, 1.0)
    th = np.linalg.lstsq(jr, yr, rcond=None)[0]
    hr = jr * (jr @ th - yr)[:, None]
    cal = calibrate(hr, jr.T @ jr, np.zeros(n_ref, np.int64), np.arange(n_ref))
    own, ref = [], []
    for _ in range(reps):
        j, y = rows(n_win, 3.0)
        h = j * (j @ th - y)[:, None]
        h_sum, gram = h.sum(axis=0), j.T @ j
        s_w = window_own_covariance(h.T @ h, h_sum, n_win)
        x, t_own = LocalTests.for_window(cal, h_sum, gram, n_win, s_window=s_w)
        own.append(t_own.global_test(x, alpha).exceeded)
        x, t_ref = LocalTests.for_window(cal, h_sum, gram, n_win)
        ref.append(t_ref.global_test(x, alpha).exceeded)
    tol = 4 * np.sqrt(alpha * (1 - alpha) / reps)
    assert abs(np.mean(own) - alpha) < tol
    assert np.mean(ref) > alpha + 5 * tol


def test_hotelling_levels_are_exact_where_chi2_over_rejects(rng):
    """T^2 = n xbar^T S^-1 xbar with S from the same n samples: Hotelling's distribution."""
    q, n, reps, alpha = 6, 30, 4000, 0.05
    hot, chi = [], []
    for _ in range(reps):
        h = rng.standard_normal((n, q)) @ np.diag([1.0, 2, 3, 0.5, 1, 4])
        s = window_own_covariance(h.T @ h, h.sum(axis=0), n)
        x = h.sum(axis=0) / np.sqrt(n)
        hot.append(LocalTests(s, np.eye(q), hotelling_n=n).global_test(x, alpha).exceeded)
        chi.append(LocalTests(s, np.eye(q)).global_test(x, alpha).exceeded)
    tol = 4 * np.sqrt(alpha * (1 - alpha) / reps)
    assert abs(np.mean(hot) - alpha) < tol
    assert np.mean(chi) > alpha + 5 * tol
    # far in the tail the equivalent stays finite and ordered
    assert np.isfinite(hotelling_equivalent(1e6, q, n))
    assert hotelling_equivalent(1e6, q, n) > hotelling_equivalent(1e3, q, n)
    with pytest.raises(ValueError):
        window_own_covariance(np.eye(q), np.zeros(q), 1)


def test_scale_divides_every_fused_statistic(rng):
    p, n = 5, 3_000
    h = rng.standard_normal((n, p))
    cal = calibrate(h, np.eye(p) * n, np.zeros(n, np.int64), np.arange(n))
    h_sum, gram = rng.standard_normal(p) * 40, np.eye(p) * 800
    x, t1 = LocalTests.for_window(cal, h_sum, gram, 800)
    _, t2 = LocalTests.for_window(cal, h_sum, gram, 800, scale=1.7)
    assert_allclose(t2.global_test(x, 0.01).statistic * 1.7, t1.global_test(x, 0.01).statistic)
    cols = [0, 2]
    assert_allclose(
        t2.minmax_test(x, cols, 0.01).statistic * 1.7, t1.minmax_test(x, cols, 0.01).statistic
    )
    # with the window's own S (Hotelling's distribution) the factor divides the chi2 value
    # the validation measured it on, so statistic * scale is the window's unscaled value
    own = np.eye(p) * 1.3
    _, h1 = LocalTests.for_window(cal, h_sum, gram, 800, s_window=own)
    _, h2 = LocalTests.for_window(cal, h_sum, gram, 800, s_window=own, scale=1.7)
    g1, g2 = h1.global_test(x, 0.01), h2.global_test(x, 0.01)
    assert_allclose(g2.statistic * 1.7, g1.statistic)
    r2 = h2.restricted([0, 1, 3])
    assert_allclose(
        r2.global_test(x[[0, 1, 3]], 0.01).statistic * 1.7,
        h1.marginal_test(x, [0, 1, 3], 0.01).statistic,
    )


def test_restricted_tests_are_those_of_the_marginal_of_x(rng):
    p = 6
    a = rng.standard_normal((p, p))
    v = a @ a.T + p * np.eye(p)
    m = rng.standard_normal((p, p)) + 3 * np.eye(p)
    x = rng.standard_normal(p) * 3
    full = LocalTests(v, m, hotelling_n=400)
    keep = np.array([0, 2, 3, 5])
    sub = full.restricted(keep)
    g = sub.global_test(x[keep], 0.01)
    marginal = full.marginal_test(x, keep, 0.01)
    assert g.dof == marginal.dof == 4
    assert_allclose(g.statistic, marginal.statistic)
    # the parameters left out are not nuisance of the min-max test: a subset's test in the
    # restricted problem is the min-max test of the 4 x 4 model alone
    alone = LocalTests(v[np.ix_(keep, keep)], m[np.ix_(keep, keep)], hotelling_n=400)
    assert_allclose(
        sub.minmax_test(x[keep], [1, 2], 0.01).statistic,
        alone.minmax_test(x[keep], [1, 2], 0.01).statistic,
    )


def test_information_shares_compare_each_group_with_the_reference():
    m_ref = np.diag([2.0, 2.0, 1.0, 1.0, 4.0])
    m_w = np.diag([1.0, 3.0, 0.02, 0.0, 4.0]) + 0.5 * (1 - np.eye(5))
    groups = [np.array([0, 1]), np.array([2, 3]), np.array([4])]
    assert_allclose(information_shares(m_w, m_ref, groups), [1.0, 0.01, 1.0])
    assert information_shares(m_w, np.zeros((5, 5)), groups).tolist() == [0.0, 0.0, 0.0]


def _unlike_tracks(rng, lengths, p, tau, sigma=1.0):
    """Samples of tracks with a mean of their own, b_t ~ N(0, tau^2 I), plus white noise."""
    track = np.repeat(np.arange(lengths.size), lengths)
    step = np.concatenate([np.arange(n) for n in lengths])
    means = rng.normal(scale=tau, size=(lengths.size, p))
    h = means[track] + rng.normal(scale=sigma, size=(track.size, p))
    return h, track.astype(np.int64), step.astype(np.int64)


def test_between_tracks_estimates_the_spread_of_the_track_means(rng):
    p, tau = 2, 0.3
    lengths = rng.integers(20, 200, size=400)
    h, track, step = _unlike_tracks(rng, lengths, p, tau)
    b, ref_sq = between_tracks(h - h.mean(axis=0), track, step, np.eye(p))
    # 400 track means: the variance estimate's sd is ~sqrt(2 / 400) of tau^2 (7 %)
    assert_allclose(np.diag(b), tau**2, rtol=0.3)
    assert ref_sq == pytest.approx(float(lengths @ lengths) / lengths.sum())
    # alike tracks: no excess (its negative part clipped)
    h0, track0, step0 = _unlike_tracks(rng, lengths, p, 0.0)
    b0, _ = between_tracks(h0 - h0.mean(axis=0), track0, step0, np.eye(p))
    assert np.trace(b0) < 0.02 * p


def test_the_window_variance_follows_its_own_track_lengths(rng):
    """A reference of many short tracks, windows of a few long ones: the reference's S
    scaled to N over-rejects; with B and the window's sum n_t^2 / N the level holds."""
    p, tau, reps, alpha = 2, 0.15, 400, 0.05
    h, track, step = _unlike_tracks(rng, rng.integers(10, 60, size=600), p, tau)
    cal = calibrate(h, np.eye(p) * h.shape[0], track, step, lag_depth=0, between=True)
    plain = calibrate(h, np.eye(p) * h.shape[0], track, step, lag_depth=0)
    assert cal.between is not None and plain.between is None
    with_b, without = [], []
    for _ in range(reps):
        lengths = rng.integers(150, 250, size=6)  # six ships that stay all window
        hw, tw, _ = _unlike_tracks(rng, lengths, p, tau)
        n = hw.shape[0]
        sq = float(lengths @ lengths) / n
        for out, c in ((with_b, cal), (without, plain)):
            x, t = LocalTests.for_window(c, hw.sum(axis=0), np.eye(p) * n, n, sq=sq)
            out.append(t.global_test(x, alpha).exceeded)
    se = np.sqrt(alpha * (1 - alpha) / reps)
    assert abs(np.mean(with_b) - alpha) < 4 * se
    assert np.mean(without) > alpha + 10 * se  # tau^2 sum n_t^2 dwarfs N sigma^2


def test_cap_tracks_bounds_one_ships_share_and_keeps_the_rest(rng):
    p, v = 2, np.eye(2)
    counts = np.full(50, 40.0)
    sums = rng.normal(size=(50, p)) * np.sqrt(counts)[:, None]
    c = float(np.sqrt(stats.chi2.ppf(0.999, p)))
    # Gaussian tracks: hardly touched
    assert_allclose(cap_tracks(sums, counts, v, c), sums.sum(axis=0), atol=1e-9 + 0.05 * 40)
    # one ship 30 standard deviations out: its share shrinks to c of its own length
    odd = sums.copy()
    odd[7] = [30.0 * np.sqrt(40.0), 0.0]
    capped = cap_tracks(odd, counts, v, c)
    expected = sums.sum(axis=0) - sums[7] + np.array([c * np.sqrt(40.0), 0.0])
    assert_allclose(capped, expected, atol=0.05 * 40)
    # a shift of every track (a filter fault) keeps most of its total
    shifted = sums + 0.3 * counts[:, None] * np.array([1.0, 0.0])
    assert cap_tracks(shifted, counts, v, c)[0] > 0.9 * shifted.sum(axis=0)[0]
    # empty slots (no samples) count for nothing
    assert_allclose(cap_tracks(np.zeros((3, p)), np.zeros(3), v, c), 0.0)


def test_a_variance_floor_calibrates_a_residual_the_reference_shows_constant() -> None:
    """The tuning test's contrasts with an exact twin are 0 in the reference: refused as
    linearly dependent without a floor, tested against it with one."""
    rng = np.random.default_rng(3)
    n = 400
    h = np.column_stack([rng.standard_normal(n), np.zeros(n)])
    track, step = np.zeros(n, np.int64), np.arange(n, dtype=np.int64)
    with pytest.raises(CalibrationError):
        calibrate(h, np.eye(2) * n, track, step, lag_depth=0)
    cal = calibrate(h, np.eye(2) * n, track, step, lag_depth=0, var_floor=np.array([0.0, 1e-4]))
    assert cal.s[1, 1] == pytest.approx(1e-4) and cal.s[0, 0] == pytest.approx(
        np.var(h[:, 0]), rel=1e-6
    )


def test_make_pd_keeps_a_positive_definite_matrix_and_clips_the_rest(rng):
    a = rng.normal(size=(30, 30))
    pd = a @ a.T + 0.1 * np.eye(30)
    asym = pd + 1e-9 * rng.normal(size=(30, 30))  # symmetrised, then kept as it is
    kept, clipped = make_pd(asym)
    assert not clipped and np.array_equal(kept, 0.5 * (asym + asym.T))
    vals, vecs = np.linalg.eigh(pd)
    vals[:3] = [-1.0, 0.0, 1e-14 * vals.max()]  # below the default floor (1e-10 of the top)
    low = (vecs * vals) @ vecs.T
    fixed, clipped = make_pd(low)
    assert clipped
    got = np.linalg.eigvalsh(fixed)
    assert got.min() == pytest.approx(1e-10 * vals.max(), rel=1e-4)
    assert np.allclose(got[3:], np.sort(vals)[3:], rtol=1e-9)
    # an explicit floor: eigenvalues at or above it are kept
    assert make_pd(pd, float(np.linalg.eigvalsh(pd).min()) * 0.5)[1] is False
    assert make_pd(pd, float(np.linalg.eigvalsh(pd).min()) * 2.0)[1] is True
