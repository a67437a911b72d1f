"""Noise twins: exact copies of a tracker with its Q or R scaled, and the fit that names a
mistuning from the shift of the tuning scores."""

from __future__ import annotations

import numpy as np
import pytest

from fdi_service.core.noise_fit import fit_noise, misfit_bound
from fdi_service.models.kinematic import KinematicTracker, cv_matrices
from fdi_service.models.noise_twins import FACTORS, hypotheses, kinematic_twins
from fdi_service.monitor.families.tuning import TwinScores
from fdi_service.schema import EstimateArrays


def _tracks(n: int, steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Reports (steps, n, 2) of n CV ships [m] and which were measured (steps, n)."""
    rng = np.random.default_rng(seed)
    pos = rng.normal(0, 1e3, (n, 2))
    vel = rng.normal(0, 5, (n, 2))
    z = np.empty((steps, n, 2))
    for k in range(steps):
        vel += rng.normal(0, 0.3, (n, 2))
        pos += 10.0 * vel
        z[k] = pos + rng.normal(0, 10.0, (n, 2))
    return z, rng.random((steps, n)) < 0.8


def _batch(k: int, age: np.ndarray, z: np.ndarray, measured: np.ndarray) -> EstimateArrays:
    """A CV filter's batch of step k: what the twins read (ages, reports, measured)."""
    n = z.shape[0]
    return EstimateArrays(
        fleet="f",
        filter_id=0,
        step=k,
        time=10.0 * k,
        ship_ids=np.arange(n, dtype=np.int64),
        track_age=age.astype(np.int64),
        y_pred=z.copy(),
        innovation=np.zeros((n, 2)),
        innovation_cov=np.tile(np.eye(2), (n, 1, 1)),
        u=np.zeros((n, 0)),
        z=z,
        measured=measured,
    )


def test_a_twin_is_the_tracker_with_its_noise_scaled() -> None:
    _, q = cv_matrices(10.0, 0.01)
    r = 100.0 * np.eye(2)
    twins = TwinScores(kinematic_twins(KinematicTracker("cv", 10.0, q, r)))
    j = hypotheses().index((8.0, 1.0))
    mistuned = KinematicTracker("cv", 10.0, 8.0 * q, r)
    z, meas = _tracks(5, 40)
    slots = np.arange(5)
    x, p = mistuned.initial(z[0])
    for k in range(40):
        m = meas[k] & (k > 0)
        twins.step(slots, _batch(k, np.full(5, k), z[k], m | (k == 0)), 5)
        if k == 0:  # the first report is the initial state
            x, p, _ = mistuned.step(x, p, z[0], np.zeros(5, bool))
            continue
        x, p, out = mistuned.step(x, p, z[k], m)
        h, ok = twins.scores(slots, warmup=0)
        assert ok.tolist() == m.tolist()
        # the twin's log det S and log NIS are the mistuned tracker's, sample by sample
        logdet = np.linalg.slogdet(out.innovation_cov)[1]
        np.testing.assert_allclose(h[j, ok, 2], logdet[ok], rtol=1e-10)
        e = out.innovation[ok]
        nis = np.einsum(
            "ni,ni->n", e, np.linalg.solve(out.innovation_cov[ok], e[..., None])[..., 0]
        )
        np.testing.assert_allclose(h[j, ok, 0], np.log(nis), rtol=1e-8)


def test_a_track_that_restarts_starts_anew_in_the_twins() -> None:
    _, q = cv_matrices(10.0, 0.01)
    scores = TwinScores(kinematic_twins(KinematicTracker("cv", 10.0, q, 100.0 * np.eye(2))))
    twins = scores.twins
    z, _ = _tracks(2, 6)
    slots = np.arange(2)
    for k in range(4):
        scores.step(slots, _batch(k, np.full(2, k), z[k], np.ones(2, bool)), 2)
    scores.step(slots, _batch(4, np.array([4, 0]), z[4], np.ones(2, bool)), 2)
    assert twins.age[:2].tolist() == [4, 0]
    _, ok = scores.scores(slots, warmup=0)
    assert ok.tolist() == [True, False]  # a new track's first report is no sample
    scores.step(slots[:1], _batch(5, np.array([5]), z[5, :1], np.ones(1, bool)), 2)
    assert twins.user_age[1] == -1  # ship 1 left: it starts anew when it comes back
    assert scores.run[1] == 0


def _means(g_q: np.ndarray, g_r: np.ndarray) -> np.ndarray:
    """Twin means (H, 3) whose predicted shifts are g_q(log2 k), g_r(log2 k) (3,) each."""
    out = [np.zeros(3)]
    out += [g_q(np.log2(k)) for k in FACTORS]
    out += [g_r(np.log2(k)) for k in FACTORS]
    return np.array(out)


def test_the_fit_names_the_kind_and_holds_the_factor_in_its_interval() -> None:
    # Q up: S up, lag-1 down; R up: S up, lag-1 up (the module docstring's signs)
    means = _means(
        lambda a: np.array([-0.2 * a, -0.05 * a, 0.5 * a]),
        lambda a: np.array([-0.3 * a, 0.05 * a, 0.6 * a]),
    )
    cov = np.diag([0.02, 0.01, 0.05]) ** 2
    true = np.log2(10.0)
    shift = np.array([-0.2 * true, -0.05 * true, 0.5 * true])
    fit = fit_noise(shift, cov, FACTORS, means)
    assert fit.kind == "q_scale" and fit.factor == pytest.approx(10.0, rel=0.02)
    assert fit.factor_ci[0] < 10.0 < fit.factor_ci[1] and fit.statistic < 0.01
    # the same shift measured with the nominal twin's reference: the traffic's own change
    # (the nominal twin's window mean minus its reference mean) is carried along
    drift = np.array([0.1, 0.0, 0.2])
    fit2 = fit_noise(shift + drift, cov, FACTORS, means + drift, reference=np.zeros(3))
    assert fit2.kind == "q_scale" and fit2.factor == pytest.approx(10.0, rel=0.02)
    # no change: nothing named; a change neither explains: nothing named, and why
    assert fit_noise(np.zeros(3), cov, FACTORS, means).kind is None
    odd = fit_noise(np.array([0.5, 0.5, -0.5]), cov, FACTORS, means)
    assert (
        odd.kind is None and odd.statistic > misfit_bound(3) and "no single factor" in str(odd.note)
    )
    # when the scores cannot tell Q from R (identical predicted shifts), it says so
    same = _means(lambda a: np.array([0, 0, a]), lambda a: np.array([0, 0, a]))
    alike = fit_noise(np.array([0, 0, 2.0]), cov, FACTORS, same)
    assert alike.kind is None and "alike" in str(alike.note)
