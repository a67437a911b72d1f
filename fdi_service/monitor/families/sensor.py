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
cycles, with d = z_l - mean of the others' reports one cycle back (x, y [m]; the angle,
heading or course, against the others' circular mean [rad], where the filters measure one),
r = (v, omega) the others' mean rates and q the filter's own, each the centred difference of
the reports on either side, (z(k) - z(k-2)) / (2 Ts) [m/s, rad/s],

.. math::

    h = Z^T W d = \begin{bmatrix} W d \\ -q^T W d \\end{bmatrix}, \\qquad
    Z^T W J = \begin{bmatrix} W & -W r \\ -q^T W & q^T W r \\end{bmatrix},
    \\qquad J = [I \\;\\; -r], \\; Z = [I \\;\\; -q],

an instrumental-variable score of theta = (b_x, b_y, b_psi, tau) in E[d] = b - v tau. The
rates are the reports' differences, not the filters' velocities: a tracker's velocity is a
shrunk estimate of the ship's (on the Solent radars its slope on the AIS speed is 0.90-0.94),
and regressing on it read a 20 s latency as 18 s. A difference of reports is unbiased but
noisy (a 20 m radar gives ~1.4 m/s at a 10 s cycle), and regressing on noisy rates would
shrink tau by the same mechanism; the instrument q fixes it: its noise is the filter's own
sensor's, independent of r's (the others' sensors), so sum q^T W r has no noise term, and it
leaves out the report at k-1 that d tests. Measured on the Solent radars: a 20 s latency
reads 20.0-20.5 s (+-0.5-0.7 s). W = diag(1, 1, sigma_x^2 / sigma_psi^2) comes from the
filter's R (the angle in position units; without an angle the b_psi row is left out:
theta = (b_x, b_y, tau)). Calibrated on the reference as every
family (:func:`fdi_service.core.lsa.calibrate`: mean and lag covariance within tracks, the
traffic variance where the kind's ships are unlike), the 4-dof (3-dof) global test joins the
alarm family, and the report gives theta's estimate M^-1 (mean h - reference mean) with its
95 % intervals (of the difference of two means, the window's and the reference's: both
errors count). The kind is named (``bias_x``, ``bias_y``, ``bias_psi`` or ``latency``) when
one of the sub-models -- position bias only, angle bias only, latency only -- explains the
change (its misfit, the global statistic less its sensitivity statistic, at most
chi2(0.999) of its dof) and every other is worse by chi2_1(0.95) or more; a position bias is
named by its larger standardised component. Measured on the ship fleet (Ts = 1 s,
sigma_psi = 0.2 deg): a heading bias of 0.4 deg in cell 2's sensor read 0.40 deg
(+-0.019 deg).

A sensor is known by the filter that uses it: in the simulator and with the replay's cell
radars each cell's filter has its own (sensor l is filter l's). With one shared feed the
filters' reports of a ship are the same, and a bias of that feed moves them all alike: no
contrast can show it, and the calibration says so ("the filters share one feed ..."). A bias
in sensor c also moves the contrasts of the filters that share ships with c, by -b times the
share of their samples shared with c: of the fired sensor tests, the one with the largest
estimate of the kind the strongest names leads (not the largest statistic: a neighbour with
more shared ships may have that), and one whose estimate is opposite in sign to the leader's
and smaller is reported as explained by it (``explained_by``), not isolated. A latency's
estimate counts with its sign: reports cannot come early, and a neighbour that shares its
ships with the late sensor alone reads as early as that sensor reads late (on the Solent
radars, -19 s beside +20 s), so the latest leads and every early one is explained by it.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from typing import Any

import numpy as np
import numpy.typing as npt

from ...core.allocation import filter_levels
from ...core.errors import CalibrationError
from ...core.lsa import Calibration, LocalTests, calibrate
from ...core.quantiles import chi2_ppf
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
#: the parameters' rows: position bias east, north [m], angle bias [rad], latency [s];
#: a filter that measures no angle has the three without it
_PARAMS = ("bias_x", "bias_y", "bias_psi", "latency")
_ALL = [0, 1, 2, 3]
_NO_ANGLE = [0, 1, 3]
#: fewest ships a filter's reference must share with others where the variance follows how
#: ships differ (as the tuning test's MIN_SHIPS)
MIN_SHIPS = 20
#: a sub-model's misfit is judged at this level; the other must be worse by chi2_1(0.95)
_NAMING = 0.999
_SEPARATION = chi2_ppf(0.95, 1)


def sensor_rows(
    hy: Array,
    he: Array,
    hm: npt.NDArray[np.bool_],
    valid: npt.NDArray[np.bool_],
    ts: Array,
    angle_w: Array,
) -> tuple[Array, Array, Array, Array, npt.NDArray[np.bool_]]:
    """The scores of one step (module docstring): the reports of one cycle back, between
    the two whose difference gives the rates.

    Parameters
    ----------
    hy, he : (L, m, HISTORY + 1, 3) arrays
        The filters' output and innovation histories of the step's ships (their sum is the
        report) [m, m, rad].
    hm : (L, m, HISTORY + 1) bool array
        Which of those steps had a report.
    valid : (L, m) bool array
        Which (filter, ship) samples of this step count.
    ts : (L,) array
        Each filter's cycle [s].
    angle_w : (L,) array
        Each filter's weight of its angle channel, sigma_x^2 / sigma_angle^2 from its R
        (0: it measures no angle) [m^2/rad^2].

    Returns
    -------
    h : (L, m, 4) array
        The scores (d_x, d_y, w d_psi, -(q_v^T d + w q_r d_psi)) [m, m, m^2/rad, m^2/s].
    rate : (L, m, 3) array
        The others' mean rates r = (v_x, v_y, omega) [m/s, m/s, rad/s]; omega is 0, and the
        angle is left out of h, where no other filter measured the angle.
    own : (L, m, 3) array
        The filter's own rates q, the instrument (0 where the angle is left out).
    weights : (L, m, 3) array
        diag W of each sample: 1, 1 and the angle's weight (0 where it is left out).
    ok : (L, m) bool array
        The samples with reports in the three cycles and at least one other filter that
        has them too.
    """
    z = hy[:, :, HISTORY - 2 :] + he[:, :, HISTORY - 2 :]  # the reports of k-2, k-1, k
    use = valid & hm[:, :, HISTORY - 2 :].all(axis=-1)
    w = use.astype(float)[..., None]  # (L, m, 1)
    cnt = w.sum(axis=0)  # (m, 1)
    ok = use & (cnt[None, :, 0] >= 2)
    others = np.maximum(cnt[None] - w, 1.0)
    zc = z[:, :, 1]
    y = zc[:, :, :2]
    d_pos = y - ((w * y).sum(axis=0)[None] - w * y) / others
    # the angle against the circular mean of the others that measure one: the filters
    # unwrap it along their own tracks, which may differ by turns
    wa = w * (angle_w > 0)[:, None, None]
    e = np.exp(1j * zc[:, :, 2:3]) * wa
    rest = e.sum(axis=0)[None] - e
    has_a = (wa.sum(axis=0)[None] - wa) > 0  # (L, m, 1): another filter measured the angle
    d_psi = np.where(has_a, np.angle(np.exp(1j * zc[:, :, 2:3]) * np.conj(rest)), 0.0)
    d = np.concatenate([d_pos, d_psi], axis=-1)
    own = (z[:, :, 2] - z[:, :, 0]) / (2.0 * ts[:, None, None])
    rate = ((w * own).sum(axis=0)[None] - w * own) / others
    rate[..., 2:3] = np.where(
        has_a,
        ((wa * own[..., 2:3]).sum(axis=0)[None] - wa * own[..., 2:3])
        / np.maximum(wa.sum(axis=0)[None] - wa, 1.0),
        0.0,
    )
    own[..., 2:3] *= has_a
    wt = np.ones(d.shape)
    wt[..., 2] = angle_w[:, None] * has_a[..., 0]
    wd = wt * d
    h = np.concatenate([wd, -np.einsum("lmi,lmi->lm", own, wd)[..., None]], axis=-1)
    return np.where(ok[..., None], h, 0.0), rate, own, wt, ok


def _gram(rate: Array, own: Array, wt: Array) -> Array:
    """Summed Z^T W J (4, 4) of samples with rates r (n, 3), own rates q (n, 3) and
    weights diag W (n, 3): J = [I | -r], Z = [I | -q] (module docstring)."""
    g = np.zeros((4, 4))
    g[:3, :3] = np.diag(wt.sum(axis=0))
    g[:3, 3] = -(wt * rate).sum(axis=0)
    g[3, :3] = -(wt * own).sum(axis=0)
    g[3, 3] = float(np.einsum("ni,ni,ni->", own, rate, wt))
    return g


class SensorFamily:
    """The sensor tests of one fleet's filters (module docstring)."""

    def __init__(self, n_filters: int) -> None:
        self.n_filters = n_filters
        #: each filter's cycle [s] and weight of its angle channel (0: none; FleetMonitor
        #: sets them from the descriptors, :meth:`set_filter`)
        self.ts = np.ones(n_filters)
        self.angle_w = np.zeros(n_filters)
        #: each filter's sigma_x [m] and sigma of its angle [rad] (the power levels' design)
        self.sigma = np.ones((n_filters, 2))
        #: whether each filter's V follows the window's track lengths (as the tuning test's)
        self.between_of: dict[int, bool] = {}
        self.clear()

    def set_filter(self, l: int, ts: float, outputs: tuple[str, ...], r: Array) -> None:
        """Filter l's cycle ``ts`` [s], measured channels and R: a filter that measures an
        angle (heading or course) has it tested, weighed by sigma_x^2 / sigma_angle^2."""
        self.ts[l] = ts
        self.angle_w[l] = r[0, 0] / r[2, 2] if len(outputs) == 3 and r[2, 2] > 0 else 0.0
        self.sigma[l] = (np.sqrt(r[0, 0]), np.sqrt(r[2, 2]) if self.angle_w[l] else 0.0)

    def _design_shift(self, l: int, tests: LocalTests, n: int) -> float:
        """sqrt of filter l's mean noncentrality at the design changes (:meth:`test`)."""
        design = np.array([self.sigma[l, 0], self.sigma[l, 0], self.sigma[l, 1], self.ts[l]])
        shifts = tests.m * design[self._rows(l)][None, :]  # column d: M delta_d
        lam = n * np.einsum("id,ij,jd->d", shifts, np.linalg.pinv(tests.v), shifts)
        return float(np.sqrt(np.mean(lam)))

    def params(self, l: int) -> list[str]:
        """Filter l's parameters, in its scores' order."""
        return [_PARAMS[i] for i in self._rows(l)]

    def _rows(self, l: int) -> list[int]:
        """Which of the four score rows filter l has (no angle row without an angle)."""
        return _ALL if self.angle_w[l] else _NO_ANGLE

    def clear(self) -> None:
        self.cals: dict[int, Calibration] = {}
        #: why a filter's sensor test is not calibrated
        self.failures: dict[int, str] = {}

    def rows(
        self, r: StepRows, filters: Iterable[int] | None = None
    ) -> dict[int, tuple[Array, Array, npt.NDArray[np.intp]]]:
        """Per filter (of ``filters``, default all), the scores (n, 4; 3 without an angle:
        d_psi left out), the summed J^T W J and the ship slots of step ``r``'s samples shared
        with another filter."""
        h, rate, own, wt, ok = sensor_rows(r.hy, r.he, r.hm, r.valid, self.ts, self.angle_w)
        out = {}
        for l in range(self.n_filters) if filters is None else filters:
            sel = np.nonzero(ok[l])[0]
            if sel.size:
                keep = self._rows(l)
                g = _gram(rate[l, sel], own[l, sel], wt[l, sel])
                out[l] = (h[l, sel][:, keep], g[np.ix_(keep, keep)], r.ships[sel])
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

    def test(self, win: WindowSums, a_fam: float, power: bool) -> list[SensorTestResult]:
        """Each calibrated filter's sensor test, its estimates and the kind it names; then
        the fired tests that the leading one explains (:func:`_explained`).

        The family spends ``a_fam`` times the share of the fleet's filters it tests in this
        window: uniformly, or with ``power`` by :func:`core.allocation.filter_levels` at
        each filter's noncentrality n (M delta)^T V^-1 (M delta) for a design change delta
        of one parameter at a time -- a bias of one sigma of its R east, north and in its
        angle, a latency of one cycle -- averaged (M from the window's rates, V from the
        reference: the traffic's, not the tested reports')."""
        ls = sorted(win.sensor_n)
        stats_of = {}
        for l in ls:
            tc = win.sensor_tracks.get(l)
            stats_of[l] = LocalTests.for_window(
                self.cals[l],
                win.sensor_sum[l],
                win.sensor_gram[l],
                win.sensor_n[l],
                sq=None if tc is None else tc.sq,
            )
        mu = [self._design_shift(l, stats_of[l][1], win.sensor_n[l]) for l in ls]
        alphas = filter_levels(mu, a_fam * len(ls) / self.n_filters, power)
        out = []
        for l, alpha in zip(ls, alphas.tolist(), strict=True):
            n = win.sensor_n[l]
            x, tests = stats_of[l]
            r = tests.global_test(x, alpha)
            m_inv = np.linalg.pinv(tests.m)  # ships at rest leave the latency unidentified
            theta = m_inv @ x / np.sqrt(n)
            # the estimate is M^-1 (window mean - reference mean): both means' errors count
            half = 1.96 * np.sqrt(np.diag(m_inv @ tests.v @ m_inv.T) * (1 / n + 1 / self.cals[l].n))
            names = self.params(l)
            kind = _kind(tests, x, r.statistic, theta, half, names) if r.exceeded else None
            est = dict(zip(names, theta.tolist(), strict=True))
            ci = dict(zip(names, half.tolist(), strict=True))
            out.append(
                SensorTestResult.model_validate(
                    {
                        **result_fields(r),
                        "filter_id": l,
                        "bias_x": est["bias_x"],
                        "bias_y": est["bias_y"],
                        "bias_ci": (ci["bias_x"], ci["bias_y"]),
                        "bias_psi": est.get("bias_psi"),
                        "bias_psi_ci": ci.get("bias_psi"),
                        "latency": est["latency"],
                        "latency_ci": ci["latency"],
                        "fault_kind": kind,
                    }
                )
            )
        return _explained(out)

    def export(self) -> dict[str, Any]:
        return {"sensor_cal": self.cals}

    def restore(self, st: dict[str, Any]) -> None:
        self.cals = st.get("sensor_cal", {})


def _kind(
    tests: LocalTests, x: Array, g: float, theta: Array, half: Array, names: list[str]
) -> str | None:
    """The kind a fired test names (module docstring), or None: the sub-model -- position
    bias, angle bias, latency -- whose misfit (the global statistic less its sensitivity
    statistic) is at most chi2(_NAMING) of its dof while every other's is worse by
    _SEPARATION or more."""
    subs = {"bias": [0, 1], "bias_psi": [2], "latency": [len(names) - 1]}
    if "bias_psi" not in names:
        del subs["bias_psi"]
    p = len(names)
    mis = {k: g - tests.sensitivity_test(x, rows, 0.5).statistic for k, rows in subs.items()}
    best = min(mis, key=lambda k: mis[k])
    if mis[best] > chi2_ppf(_NAMING, p - len(subs[best])):
        return None
    if any(mis[k] - mis[best] < _SEPARATION for k in mis if k != best):
        return None
    if best == "bias":
        z = np.abs(theta[:2]) / np.maximum(half[:2], 1e-12)
        return "bias_x" if z[0] >= z[1] else "bias_y"
    return best


def _size(r: SensorTestResult, kind: str) -> float:
    """The size of test ``r``'s estimate of a fault of ``kind`` [s, m or rad]; a latency's
    is signed (reports cannot come early: a neighbour of a late sensor reads early, by as
    much where it shares its ships with that sensor alone)."""
    if kind == "latency":
        return r.latency
    if kind == "bias_psi":
        return abs(r.bias_psi or 0.0)
    return float(np.hypot(r.bias_x, r.bias_y))


def _explained(results: list[SensorTestResult]) -> list[SensorTestResult]:
    """Mark the fired tests that the leading fired one explains (module docstring)."""
    fired = [r for r in results if r.exceeded]
    if len(fired) < 2:
        return results
    # the faulty sensor's estimate is the fault's full size; a neighbour's is that times the
    # share of its samples shared with it, however many samples (and so however large a
    # statistic) it has: of the fired tests, the largest estimate of the kind the strongest
    # names leads (on the Solent radars a neighbour with more shared ships had the larger
    # statistic in 2 of 12 windows of a 20 s latency, and was isolated)
    lead = max(fired, key=lambda r: r.statistic)
    kind = lead.fault_kind
    top = lead if kind is None else max(fired, key=lambda r: _size(r, kind))
    b_top = np.array([top.bias_x, top.bias_y])
    mirrors = [r.filter_id for r in fired if r is not top and _mirror(r, top)]
    out = []
    for r in results:
        b = np.array([r.bias_x, r.bias_y])
        opposite = float(b @ b_top) < 0 and float(b @ b) < float(b_top @ b_top)
        later = top.latency > 0 > r.latency
        turned = (
            top.fault_kind == "bias_psi"
            and r.bias_psi is not None
            and top.bias_psi is not None
            and r.bias_psi * top.bias_psi < 0
            and abs(r.bias_psi) < abs(top.bias_psi)
        )
        if (
            r is not top
            and r.exceeded
            and (opposite or turned or (top.fault_kind == "latency" and later))
        ):
            r = r.model_copy(update={"explained_by": top.filter_id})
        if r is top and mirrors:
            r = r.model_copy(update={"mirrored_by": mirrors})
        out.append(r)
    return out


def _mirror(r: SensorTestResult, top: SensorTestResult) -> bool:
    """Whether ``r``'s bias estimate is the opposite of ``top``'s within their intervals
    (a position or angle bias: a latency's sign tells the two apart)."""
    kind = top.fault_kind
    if kind in ("bias_x", "bias_y"):
        d = np.array([r.bias_x + top.bias_x, r.bias_y + top.bias_y])
        ci = np.hypot(np.array(r.bias_ci), np.array(top.bias_ci))
        return bool(np.all(np.abs(d) <= ci)) and float(np.hypot(r.bias_x, r.bias_y)) > 0
    if kind == "bias_psi" and r.bias_psi is not None and top.bias_psi is not None:
        ci = float(np.hypot(r.bias_psi_ci or 0.0, top.bias_psi_ci or 0.0))
        return abs(r.bias_psi + top.bias_psi) <= ci
    return False
