"""The sensor test (beyond the chapter): is a cell's sensor reporting where the others do?

A constant position bias in one cell's sensor is invisible in that cell's own innovations:
its filter starts a ship's track on the biased reports and follows them, consistent and
white. What shows it is the other sensors that report the same ship in the same cycle (the
cells' overlaps): sensor l's reports sit b off theirs. A sensor whose reports come tau late
puts them behind the ship, -v tau off the others', v the ship's velocity. The test compares
the *reports* the filters were fed (their measurements z), not the filters' outputs: an
output moves with its filter's tuning too (a tracker whose process noise is ten times larger
lags less behind a turning ship, and its neighbours would look late against it), a report
does not. Per sample of filter l whose ship at least one other filter measured in the same
step, with d = z_l - mean of the others' reports (x, y) [m] and v the others' mean velocity
from their outputs HISTORY cycles apart [m/s] (one cycle's difference is noisy enough to
dilute the latency's regression: errors in v),

.. math::

    h = \\begin{bmatrix} d \\\\ -v^T d \\end{bmatrix}, \\qquad
    J^T J = \\begin{bmatrix} I & -v \\\\ -v^T & |v|^2 \\end{bmatrix},

the efficient score of theta = (b_x, b_y, tau) in E[d] = b - v tau (unit weight). Calibrated
on the reference as every family (:func:`fdi_service.core.lsa.calibrate`: mean and lag
covariance within tracks, the traffic variance where the kind's ships are unlike), the 3-dof
global test joins the alarm family, and the report gives theta's estimate
M^-1 (mean h - reference mean) with its 95 % intervals. The kind is named (``bias_x``,
``bias_y`` or ``latency``) when one of the sub-models -- bias only, latency only -- explains
the change (its misfit, the global statistic less its sensitivity statistic, at most
chi2(0.999) of its dof) and the other does not come within chi2_1(0.95) of it; a bias is
named by its larger standardised component.

A sensor is known by the filter that uses it: in the simulator and with the replay's
cell radars each cell's filter has its own (sensor l is filter l's). With one shared feed the
filters' reports of a ship are the same, and a bias of that feed moves them all alike: no
contrast can show it, and the calibration says so ("the filters share one feed ..."). A
heading bias is not tested yet (x, y only). A bias in sensor c also moves the contrasts of
the filters that share ships with c, by -b times the share of their samples shared with c:
of the fired sensor tests, one whose estimate is opposite in sign to the strongest one's and
smaller is reported as explained by it (``explained_by``), not isolated.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy import stats

from ...core.errors import CalibrationError
from ...core.lsa import Calibration, LocalTests, calibrate
from ...core.surrogate import HISTORY
from ...schema import SensorTestResult
from ..reference import ReferenceBuffer
from ..results import result_fields
from ..rows import StepRows
from ..sums import TrackCounts, WindowSums, add_to
from . import CalibrationContext

__all__ = ["SensorFamily", "sensor_rows"]

log = logging.getLogger(__name__)
Array = npt.NDArray[np.float64]
#: the parameters: position bias east, north [m], latency [s]
P = 3
#: fewest ships a filter's reference must share with others where the variance follows how
#: ships differ (as the tuning test's MIN_SHIPS)
MIN_SHIPS = 20
#: a sub-model's misfit is judged at this level; the other must be worse by chi2_1(0.95)
_NAMING = 0.999
_SEPARATION = float(stats.chi2.ppf(0.95, 1))


def sensor_rows(
    hy: Array, z: Array, valid: npt.NDArray[np.bool_], ts: Array
) -> tuple[Array, Array, npt.NDArray[np.bool_]]:
    """The scores of one step (module docstring).

    Parameters
    ----------
    hy : (L, m, HISTORY + 1, 3) array
        The filters' output histories of the step's ships [m, m, rad].
    z : (L, m, 3) array
        Their measurements of this step [m, m, rad].
    valid : (L, m) bool array
        Which (filter, ship) samples count.
    ts : (L,) array
        Each filter's cycle [s].

    Returns
    -------
    h : (L, m, 3) array
        The scores (d_x, d_y, -v^T d) [m, m, m^2/s].
    v : (L, m, 2) array
        The others' mean velocity [m/s].
    ok : (L, m) bool array
        The samples with at least one other filter on the same ship.
    """
    w = valid.astype(float)[..., None]  # (L, m, 1)
    y = z[:, :, :2]
    vel = (hy[:, :, HISTORY, :2] - hy[:, :, 0, :2]) / (HISTORY * ts[:, None, None])
    cnt = w.sum(axis=0)  # (m, 1)
    ok = valid & (cnt[None, :, 0] >= 2)
    others = np.maximum(cnt[None] - w, 1.0)
    d = y - ((w * y).sum(axis=0)[None] - w * y) / others
    v = ((w * vel).sum(axis=0)[None] - w * vel) / others
    h = np.concatenate([d, -np.einsum("lmi,lmi->lm", v, d)[..., None]], axis=-1)
    return np.where(ok[..., None], h, 0.0), v, ok


def _gram(v: Array) -> Array:
    """Summed J^T J (3, 3) of samples with velocities v (n, 2)."""
    g = np.zeros((P, P))
    g[0, 0] = g[1, 1] = v.shape[0]
    g[:2, 2] = g[2, :2] = -v.sum(axis=0)
    g[2, 2] = float(np.einsum("ni,ni->", v, v))
    return g


class SensorFamily:
    """The sensor tests of one fleet's filters (module docstring)."""

    def __init__(self, n_filters: int) -> None:
        self.n_filters = n_filters
        #: each filter's cycle [s] (FleetMonitor sets them from the descriptors)
        self.ts = np.ones(n_filters)
        #: whether each filter's V follows the window's track lengths (as the tuning test's)
        self.between_of: dict[int, bool] = {}
        self.clear()

    def clear(self) -> None:
        self.cals: dict[int, Calibration] = {}
        #: why a filter's sensor test is not calibrated
        self.failures: dict[int, str] = {}

    def rows(
        self, r: StepRows, filters: Iterable[int] | None = None
    ) -> dict[int, tuple[Array, Array, npt.NDArray[np.intp]]]:
        """Per filter (of ``filters``, default all), the scores (n, 3), the summed J^T J and
        the ship slots of step ``r``'s samples shared with another filter."""
        h, v, ok = sensor_rows(r.hy, r.z, r.valid, self.ts)
        out = {}
        for l in range(self.n_filters) if filters is None else filters:
            sel = np.nonzero(ok[l])[0]
            if sel.size:
                out[l] = (h[l, sel], _gram(v[l, sel]), r.ships[sel])
        return out

    def add_reference(self, r: StepRows, ref: ReferenceBuffer) -> None:
        for l, (h, gram, slots) in self.rows(r).items():
            ref.sensor[l].add(
                h=h,
                gram=gram[None],
                track=slots.astype(np.int64),
                step=np.full(slots.size, r.k, np.int64),
            )

    def calibrate(self, ctx: CalibrationContext) -> None:
        """Calibrate each filter's sensor scores (a filter that shares no ships has none)."""
        for l, st in ctx.reference.sensor.items():
            if st.n == 0:
                self.failures[l] = (
                    "sensor test not calibrated: no other filter tracked this filter's ships "
                    "in the reference period"
                )
                continue
            between = self.between_of.get(l, True)
            ships = int(np.unique(st.get("track")).size)
            if between and ships < MIN_SHIPS:
                self.failures[l] = (
                    f"sensor test not calibrated: {ships} ships shared with other filters in "
                    f"the reference period (it needs {MIN_SHIPS}: its variance comes from how "
                    "ships differ)"
                )
                continue
            h = st.get("h")
            spread = np.sqrt(np.mean(h[:, :2] ** 2)) if h.size else 0.0
            if spread < 1e-9:
                self.failures[l] = (
                    "sensor test not calibrated: the filters' reports of shared ships do not "
                    "differ -- they share one feed, and a bias of that feed moves them all "
                    "alike: no contrast between them can show it"
                )
                continue
            try:
                self.cals[l] = calibrate(
                    h,
                    st.get("gram").sum(axis=0),
                    st.get("track"),
                    st.get("step"),
                    samples_per_step=st.n / ctx.reference.n_steps,
                    between=between,
                    **ctx.lag_options,
                )
            except CalibrationError as exc:
                log.warning("fleet %s filter %d: sensor test not calibrated: %s", ctx.fleet, l, exc)
                self.failures[l] = f"sensor test not calibrated: {exc}"

    def accumulate(self, r: StepRows, win: WindowSums) -> None:
        for l, (h, gram, slots) in self.rows(r, sorted(self.cals)).items():
            add_to(win.sensor_sum, l, h.sum(axis=0))
            add_to(win.sensor_gram, l, gram)
            add_to(win.sensor_n, l, h.shape[0])
            if self.cals[l].between is not None:
                add_to(win.sensor_tracks, l, TrackCounts.of(slots))

    def test(self, win: WindowSums, alpha: float) -> list[SensorTestResult]:
        """Each calibrated filter's 3-dof sensor test at level ``alpha``, its estimates and
        the kind it names; then the fired tests that the strongest one explains."""
        out = []
        for l in sorted(win.sensor_n):
            n = win.sensor_n[l]
            tc = win.sensor_tracks.get(l)
            x, tests = LocalTests.for_window(
                self.cals[l],
                win.sensor_sum[l],
                win.sensor_gram[l],
                n,
                sq=None if tc is None else tc.sq,
            )
            r = tests.global_test(x, alpha)
            m_inv = np.linalg.pinv(tests.m)  # ships at rest leave the latency unidentified
            theta = m_inv @ x / np.sqrt(n)
            half = 1.96 * np.sqrt(np.diag(m_inv @ tests.v @ m_inv.T) / n)
            kind = _kind(tests, x, r.statistic, theta, half) if r.exceeded else None
            out.append(
                SensorTestResult.model_validate(
                    {
                        **result_fields(r),
                        "filter_id": l,
                        "bias_x": float(theta[0]),
                        "bias_y": float(theta[1]),
                        "bias_ci": (float(half[0]), float(half[1])),
                        "latency": float(theta[2]),
                        "latency_ci": float(half[2]),
                        "fault_kind": kind,
                    }
                )
            )
        return _explained(out)

    def export(self) -> dict[str, Any]:
        return {"sensor_cal": self.cals}

    def restore(self, st: dict[str, Any]) -> None:
        self.cals = st.get("sensor_cal", {})


def _kind(tests: LocalTests, x: Array, g: float, theta: Array, half: Array) -> str | None:
    """The kind a fired test names (module docstring), or None."""
    mis_b = g - tests.sensitivity_test(x, [0, 1], 0.5).statistic
    mis_t = g - tests.sensitivity_test(x, [2], 0.5).statistic
    ok_b = mis_b <= stats.chi2.ppf(_NAMING, 1)
    ok_t = mis_t <= stats.chi2.ppf(_NAMING, 2)
    if ok_b and mis_t - mis_b >= _SEPARATION:
        z = np.abs(theta[:2]) / np.maximum(half[:2], 1e-12)
        return "bias_x" if z[0] >= z[1] else "bias_y"
    if ok_t and mis_b - mis_t >= _SEPARATION:
        return "latency"
    return None


def _explained(results: list[SensorTestResult]) -> list[SensorTestResult]:
    """Mark the fired tests that the strongest fired one explains (module docstring)."""
    fired = [r for r in results if r.exceeded]
    if len(fired) < 2:
        return results
    top = max(fired, key=lambda r: r.statistic)
    b_top = np.array([top.bias_x, top.bias_y])
    out = []
    for r in results:
        b = np.array([r.bias_x, r.bias_y])
        opposite = float(b @ b_top) < 0 and float(b @ b) < float(b_top @ b_top)
        later = (r.latency * top.latency < 0) and abs(r.latency) < abs(top.latency)
        if r is not top and r.exceeded and (opposite or (top.fault_kind == "latency" and later)):
            r = r.model_copy(update={"explained_by": top.filter_id})
        out.append(r)
    return out
