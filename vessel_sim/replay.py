"""Replay of recorded AIS traffic through a grid of kinematic trackers (``fleet-sim replay``).

The reports of a file (:mod:`vessel_sim.ais`, cleaned) are projected to the plane with a
geodetic reference at the traffic's centre (pyproj, azimuthal equidistant), a grid is laid
over the traffic, and each cell runs a CV or CT tracker (:mod:`fdi_service.models.kinematic`)
per ship at a fixed cycle T:

- cycle k ends at t0 + k T (t0 the first report); a ship is *measured* in cycle k if a
  report of it arrived in (t0 + (k-1) T, t0 + k T]; the latest one is used, moved to the
  cycle's end along its reported speed and course (dead reckoning over less than T: the
  scan-synchronous form of an asynchronous feed). A cycle without a report predicts only.
- cell l tracks a ship while its latest report (at most ``max_coast`` old) lies in the cell's
  coverage, the cell grown by ``overlap`` of its side on every edge: overlapping cells see the
  same report. A track starts on a report, ends when the ship leaves or falls silent, and
  starts anew (track age 0) when it comes back.
- sensors: with ``radar_noise`` None every cell uses the AIS report itself (one shared
  sensor); with a sigma [m] each cell has its own noisy plot of it (independent coastal
  radars), R growing by sigma^2.
- faults: a cell's tracker runs on a wrong model from ``at`` to ``end`` [s from the first
  report]: its white-acceleration intensity (``accel_psd``), turn intensity (``turn_psd``) or
  its cycle (``ts``, the filter's F and Q made for another T) off by a factor; the
  descriptors keep the nominal values, as a mistuned tracker's would.

It publishes what the simulator publishes (descriptors, binary estimate batches: schema
version 2, outputs x, y, no input, measured flags). Vectorised over ships; one loop over
cells per cycle.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fdi_service.models.geo import to_plane
from fdi_service.models.kinematic import KinematicTracker, ct_noise, cv_matrices
from fdi_service.schema import (
    EstimateArrays,
    FaultAck,
    FaultCommand,
    FilterDescriptor,
    Geodetic,
    Grid,
)

from .ais import AisReports

__all__ = [
    "CycleReports",
    "Replay",
    "ReplayConfig",
    "ReplayFault",
    "ReplayStep",
    "parse_replay_fault",
    "sample_path",
    "AIS_SIGMA",
    "FAULT_PARAMS",
    "SENSOR_KINDS",
    "TUNING_KINDS",
]

log = logging.getLogger(__name__)
Array = npt.NDArray[np.float64]
#: AIS (GNSS) position error [m], one sigma per axis: what R assumes for a report
AIS_SIGMA = 3.0
#: a tracker's model parameters a fault may change (by a factor or a relative change)
FAULT_PARAMS = ("accel_psd", "turn_psd", "ts")
#: a tracker's tuning: its Q or R times a factor
TUNING_KINDS = ("q_scale", "r_scale")
#: a sensor's faults, with their units: a position bias east or north [m], reports applied
#: late [s], a share of its reports lost [-]
SENSOR_KINDS = {"bias_x": "m", "bias_y": "m", "latency": "s", "dropout": "-"}


@dataclass(frozen=True)
class ReplayFault:
    """From ``at`` to ``end`` [s]: cell ``filter_id``'s tracker uses ``param`` x ``factor``
    (``param`` a model parameter or ``q_scale``/``r_scale``), or, with ``sensor``, cell
    ``filter_id``'s sensor has the fault ``param`` of size ``factor`` (in the kind's unit,
    :data:`SENSOR_KINDS`)."""

    filter_id: int
    param: str
    factor: float
    at: float = 0.0
    end: float | None = None
    sensor: bool = False

    def active(self, t: float) -> bool:
        return t >= self.at and (self.end is None or t < self.end)

    @property
    def label(self) -> str:
        """E.g. "filter 2: q_scale x10" or "sensor 3: bias_x 5 m"."""
        if self.sensor:
            return (
                f"sensor {self.filter_id}: {self.param} {self.factor:g} {SENSOR_KINDS[self.param]}"
            )
        return f"filter {self.filter_id}: {self.param} x{self.factor:g}"


def _factor(spec: str, c: str, bare: str = "change") -> float:
    """The factor of a change: ``x4`` / ``x0.25``, a relative change ``+30%``, and a bare
    number as a relative change (``-0.2``; ``bare`` "change") or as the factor itself
    (``10``; ``bare`` "factor", the tuning kinds')."""
    try:
        if c.lower().startswith("x"):
            return float(c[1:])
        if c.endswith("%"):
            return 1.0 + float(c[:-1]) / 100
        return float(c) if bare == "factor" else 1.0 + float(c)
    except ValueError:
        raise ValueError(
            f"fault spec {spec!r}: change {c!r} is not x<factor> or a change"
        ) from None


def parse_replay_fault(spec: str) -> ReplayFault:
    """A replay fault from its spec (``fleet-sim replay --fault``).

    - ``filter=2,param=accel_psd,change=x4`` -- a model parameter (``accel_psd``,
      ``turn_psd``, ``ts``) by a factor (``x4``, ``x0.25``) or a relative change (``+30%``,
      ``-0.2``);
    - ``filter=2,kind=q_scale,change=10`` -- the tracker's Q (``q_scale``) or R
      (``r_scale``) times a factor (``10``, ``x10`` and ``0.25`` alike);
    - ``sensor=3,kind=bias_x,change=5`` -- cell 3's sensor: a position bias east
      (``bias_x``) or north (``bias_y``) [m], reports applied late (``latency`` [s]) or a
      share of them lost (``dropout``, 0-1). With one shared AIS feed every cell's sensor is
      that feed: ``sensor=0`` names it.

    ``at`` and ``end`` (optional) are seconds from the first report.
    """
    f: dict[str, str] = {}
    for part in spec.split(","):
        k, sep, v = part.partition("=")
        if not sep:
            raise ValueError(f"fault spec {spec!r}: {part!r} is not key=value")
        f[k.strip()] = v.strip()
    unknown = set(f) - {"filter", "sensor", "param", "kind", "change", "at", "end"}
    target = [k for k in ("filter", "sensor") if k in f]
    what = [k for k in ("param", "kind") if k in f]
    if unknown or len(target) != 1 or len(what) != 1 or "change" not in f:
        raise ValueError(
            f"fault spec {spec!r}: needs filter=L or sensor=C, param= or kind=, change= "
            "(at, end optional)"
        )
    name, sensor = f[what[0]], target[0] == "sensor"
    c = f["change"]
    if sensor:
        if name not in SENSOR_KINDS:
            raise ValueError(f"a sensor fault's kind is one of {tuple(SENSOR_KINDS)}, not {name!r}")
        try:
            size = float(c)
        except ValueError:
            raise ValueError(f"fault spec {spec!r}: change {c!r} is not a number") from None
        if not math.isfinite(size) or (name == "latency" and size < 0):
            raise ValueError(f"fault spec {spec!r}: {name} must be finite (latency >= 0)")
        if name == "dropout" and not 0.0 <= size <= 1.0:
            raise ValueError(f"fault spec {spec!r}: dropout is a share of reports, 0-1")
    else:
        if name not in FAULT_PARAMS + TUNING_KINDS:
            raise ValueError(
                f"a replay filter fault is one of {FAULT_PARAMS + TUNING_KINDS}, not {name!r}"
            )
        size = _factor(spec, c, "factor" if name in TUNING_KINDS else "change")
        if not (math.isfinite(size) and size > 0):
            raise ValueError(f"fault spec {spec!r}: the factor must be > 0")
    at = float(f.get("at", 0.0))
    end = float(f["end"]) if "end" in f else None
    if not (math.isfinite(at) and at >= 0):
        raise ValueError(f"fault spec {spec!r}: at must be finite and >= 0")
    if end is not None and not (math.isfinite(end) and end > at):
        raise ValueError(f"fault spec {spec!r}: end must be finite and after at")
    return ReplayFault(int(f[target[0]]), name, size, at, end, sensor)


@dataclass
class ReplayConfig:
    """How the recorded traffic is replayed (module docstring)."""

    fleet: str = "replay"
    grid: tuple[int, int] | None = None  # None: chosen from the traffic's extent
    cycle: float = 10.0  # [s]
    model: str = "cv"
    radar_noise: float | None = None  # [m]
    accel_psd: float = 0.01  # [m^2/s^3]
    turn_psd: float = 1e-6  # [rad^2/s^3]
    overlap: float = 0.25  # of a cell's side
    max_coast: float = 180.0  # [s]
    seed: int = 0
    #: where the cycles start: t0 - phase, 0 <= phase < cycle [s] (a Monte Carlo of one
    #: file varies it: other cycles see other reports)
    phase: float = 0.0
    faults: list[ReplayFault] = field(default_factory=list)

    @property
    def ts(self) -> float:
        return self.cycle


@dataclass
class CycleReports:
    """One cycle's reports: cycle ``k`` ending at ``t`` [s from the first report]; per ship
    (n, the replay's ``ids``) its reported speed [m/s] and course [rad]; per cell and ship
    (L, n) whether the cell's sensor has a report of it (``measured``: a report arrived and
    the sensor did not lose it), the plot ``z`` [m] (the report, or each radar's noisy plot
    of it, with the sensor's faults) and whether the cell sees the ship (``inside``)."""

    k: int
    t: float
    measured: npt.NDArray[np.bool_]
    z: Array
    sog: Array
    cog: Array
    inside: npt.NDArray[np.bool_]


@dataclass
class ReplayStep:
    """One cycle: its index, end time [s from the first report], the cells' batches."""

    step: int
    time: float
    estimates: list[EstimateArrays]


def sample_path() -> Path:
    """The packaged real AIS sample (Solent, 2016-01-12; MIT, Crown Copyright Dstl: see
    ``vessel_sim/data/README.md`` and its licence)."""
    return Path(__file__).parent / "data" / "SolentAIS_20160112_130211.csv.gz"


def _auto_grid(width: float, height: float) -> tuple[int, int]:
    """Rows and columns for an area [m]: cells of about 20 km (a coastal radar's or a VTS
    sector's reach), 1-4 per side."""
    return (
        int(np.clip(round(height / 20_000.0), 1, 4)),
        int(np.clip(round(width / 20_000.0), 1, 4)),
    )


class Replay:
    """Recorded reports -> per-cycle estimate batches of a grid of trackers (module docstring).

    Parameters
    ----------
    reports : AisReports
        Cleaned reports (:func:`vessel_sim.ais.clean`).
    cfg : ReplayConfig
        The replay's options.
    """

    def __init__(self, reports: AisReports, cfg: ReplayConfig) -> None:
        if reports.n == 0:
            raise ValueError("no report to replay")
        if cfg.model not in ("cv", "ct"):
            raise ValueError(f"model {cfg.model!r}: cv or ct")
        if not (cfg.cycle > 0 and math.isfinite(cfg.cycle)):
            raise ValueError("the cycle must be a positive number of seconds")
        self.cfg = cfg
        self.rng = np.random.default_rng(cfg.seed)
        lat0 = round(float((reports.lat.min() + reports.lat.max()) / 2), 4)
        lon0 = round(float((reports.lon.min() + reports.lon.max()) / 2), 4)
        self.geodetic = Geodetic(origin_lat=lat0, origin_lon=lon0)
        x, y = to_plane(self.geodetic, reports.lat, reports.lon)
        self.t0 = float(reports.t.min()) - cfg.phase % cfg.cycle
        self.ids, ship = np.unique(reports.mmsi, return_inverse=True)
        self.n_vessels = 0  # no truth to publish
        n = self.ids.size
        # the reports by cycle: cycle k holds (t0 + (k-1) T, t0 + k T]
        cyc = np.ceil((reports.t - self.t0) / cfg.cycle - 1e-9).astype(np.int64)
        self.n_steps = int(cyc.max()) + 1
        # dead reckoning to the cycle's end along the reported speed and course
        lead = cyc * cfg.cycle - (reports.t - self.t0)
        sog = np.nan_to_num(reports.sog)
        cog = reports.cog
        move = np.isfinite(cog)
        x = x + np.where(move, sog * np.cos(np.nan_to_num(cog)) * lead, 0.0)
        y = y + np.where(move, sog * np.sin(np.nan_to_num(cog)) * lead, 0.0)
        order = np.lexsort((reports.t, ship, cyc))
        self._cyc, self._ship = cyc[order], ship[order]
        self._x, self._y = x[order], y[order]
        self._sog, self._cog = sog[order], cog[order]
        self._bounds = np.searchsorted(self._cyc, np.arange(self.n_steps + 1))
        # the grid over the traffic
        xmin, xmax, ymin, ymax = x.min(), x.max(), y.min(), y.max()
        rows, cols = cfg.grid or _auto_grid(xmax - xmin, ymax - ymin)
        side = float(max((xmax - xmin) / cols, (ymax - ymin) / rows, 100.0)) * 1.001
        cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
        origin = (float(cx - side * cols / 2), float(cy - side * rows / 2))
        self.grid = Grid(
            rows=rows, cols=cols, cell_size=side, origin=origin, geodetic=self.geodetic
        )
        self.n_filters = nl = rows * cols
        r_, c_ = np.divmod(np.arange(nl), cols)
        self.centres = np.column_stack(
            [origin[0] + (c_ + 0.5) * side, origin[1] + (r_ + 0.5) * side]
        )
        m = cfg.overlap * side
        self.coverage = np.column_stack(
            [
                self.centres[:, 0] - side / 2 - m,
                self.centres[:, 0] + side / 2 + m,
                self.centres[:, 1] - side / 2 - m,
                self.centres[:, 1] + side / 2 + m,
            ]
        )
        sigma2 = AIS_SIGMA**2 + (cfg.radar_noise or 0.0) ** 2
        self.r = sigma2 * np.eye(2)
        self.q = self._q(cfg.cycle, cfg.accel_psd, cfg.turn_psd)
        self.nominal = KinematicTracker(cfg.model, cfg.cycle, self.q, self.r)
        self._faulty: dict[tuple[float, ...], KinematicTracker] = {}
        for f in cfg.faults:
            self._check_fault(f)
        nx = self.nominal.nx
        # per (cell, ship): predicted state and covariance, track age, active, last report
        self.x = np.zeros((nl, n, nx))
        self.p = np.zeros((nl, n, nx, nx))
        self.age = np.zeros((nl, n), np.int64)
        self.active = np.zeros((nl, n), bool)
        self.last_t = np.full(n, -np.inf)
        self.last_xy = np.zeros((n, 2))
        self.k = 0
        self.reports = reports
        log.info(
            "replay: %d reports of %d vessels over %.0f s, %dx%d grid of %.0f m cells, "
            "%s tracker at %g s (%d cycles), %s",
            reports.n,
            n,
            self.n_steps * cfg.cycle,
            rows,
            cols,
            side,
            cfg.model,
            cfg.cycle,
            self.n_steps,
            "shared AIS sensor"
            if cfg.radar_noise is None
            else f"independent radars (sigma {cfg.radar_noise:g} m)",
        )

    def _q(self, ts: float, accel: float, turn: float) -> Array:
        if self.cfg.model == "cv":
            return cv_matrices(ts, accel)[1]
        return ct_noise(ts, accel, turn)

    # ---------------------------------------------------------------- contract
    def descriptors(self) -> list[FilterDescriptor]:
        cfg = self.cfg
        params = {"accel_psd": cfg.accel_psd}
        if cfg.model == "ct":
            params["turn_psd"] = cfg.turn_psd
        side = self.grid.cell_size
        return [
            FilterDescriptor(
                fleet=cfg.fleet,
                filter_id=l,
                n_filters=self.n_filters,
                grid=self.grid,
                cell_centre=(float(self.centres[l, 0]), float(self.centres[l, 1])),
                cell_spread=side / 2,
                coverage=tuple(float(v) for v in self.coverage[l]),
                model_kind=cfg.model,
                filter_kind=f"kf-{cfg.model}",
                parameters=params,
                outputs=("x", "y"),
                inputs=(),
                ts=cfg.cycle,
                process_noise=self.q.tolist(),
                measurement_noise=self.r.tolist(),
            )
            for l in range(self.n_filters)
        ]

    def inject(self, cmd: FaultCommand) -> FaultAck:
        """A fault command over Zenoh: a tracker's Q or R scale, or a sensor's bias, latency
        or dropout, from ``at`` (None: now) [s from the first report]. Ship-model parameters
        (m11 ... d33), which a kinematic tracker has not, and a heading bias, which it does
        not measure, are refused with the forms that exist."""
        if cmd.fleet != self.cfg.fleet:
            return FaultAck(accepted=False, message=f"this replay runs fleet {self.cfg.fleet!r}")
        if cmd.kind not in TUNING_KINDS and cmd.kind not in SENSOR_KINDS:
            what = cmd.param if cmd.kind == "param" else cmd.kind
            return FaultAck(
                accepted=False,
                message=f"a replay's trackers have no {what}: over Zenoh kind "
                f"{'|'.join(TUNING_KINDS)} (filter_id) or {'|'.join(SENSOR_KINDS)} "
                f"(sensor_id); fleet-sim replay --fault also takes "
                f"filter=L,param={'|'.join(FAULT_PARAMS)},change=x4",
                command=cmd,
            )
        now = self.k * self.cfg.cycle
        sensor = cmd.kind in SENSOR_KINDS
        target = cmd.sensor_id if sensor else cmd.filter_id
        assert target is not None  # FaultCommand checks that the kind's id is given
        at = now if cmd.at is None else max(cmd.at, now)
        try:
            if cmd.end is not None and cmd.end <= at:
                raise ValueError(f"end {cmd.end:g} s is not after the start {at:g} s")
            f = ReplayFault(target, cmd.kind, cmd.change, at, cmd.end, sensor)
            self._check_fault(f)
        except ValueError as exc:
            return FaultAck(accepted=False, message=str(exc), command=cmd)
        self.cfg.faults.append(f)
        return FaultAck(
            accepted=True,
            command=cmd,
            start_step=int(math.ceil(at / self.cfg.cycle)),
            message=f"{cmd.target}: {cmd.what} from {at:g} s"
            + ("" if cmd.end is None else f" to {cmd.end:g} s"),
        )

    def _check_fault(self, f: ReplayFault) -> None:
        """ValueError for a fault whose cell or sensor the replay does not have."""
        if f.sensor and self.cfg.radar_noise is None and f.filter_id != 0:
            raise ValueError(
                f"{f.label}: with one shared AIS feed the only sensor is the feed, sensor=0 "
                "(--radar-noise gives each cell its own)"
            )
        if f.filter_id >= self.n_filters:
            raise ValueError(
                f"{f.label}: the grid has {self.n_filters} cells (0-{self.n_filters - 1})"
            )

    def _tracker(self, l: int, t: float) -> KinematicTracker:
        cfg = self.cfg
        vals = {
            "accel_psd": cfg.accel_psd,
            "turn_psd": cfg.turn_psd,
            "ts": cfg.cycle,
            "q_scale": 1.0,
            "r_scale": 1.0,
        }
        hit = False
        for f in cfg.faults:
            if not f.sensor and f.filter_id == l and f.active(t):
                vals[f.param] *= f.factor
                hit = True
        if not hit:
            return self.nominal
        key = (vals["ts"], vals["accel_psd"], vals["turn_psd"], vals["q_scale"], vals["r_scale"])
        if key not in self._faulty:  # made once per wrong model, not every cycle
            q = self._q(*key[:3]) * vals["q_scale"]
            self._faulty[key] = KinematicTracker(cfg.model, vals["ts"], q, self.r * vals["r_scale"])
        return self._faulty[key]

    # ---------------------------------------------------------------- a cycle
    @property
    def done(self) -> bool:
        return self.k >= self.n_steps

    def next_reports(self) -> CycleReports:
        """The next cycle's reports and which cells see which ships (and advance the cycle
        count): what a user's own trackers take instead of :meth:`step`, as the examples in
        ``clients/examples`` do."""
        k = self.k
        cfg = self.cfg
        t = k * cfg.cycle
        a, b = self._bounds[k], self._bounds[k + 1]
        n = self.ids.size
        measured = np.zeros(n, bool)
        zxy = np.zeros((n, 2))
        sog = np.zeros(n)
        cog = np.zeros(n)
        # the latest report of each ship in the cycle (rows sorted by ship, then time)
        sh = self._ship[a:b]
        if sh.size:
            last = np.r_[sh[1:] != sh[:-1], True]
            who = sh[last]
            measured[who] = True
            zxy[who, 0], zxy[who, 1] = self._x[a:b][last], self._y[a:b][last]
            sog[who], cog[who] = self._sog[a:b][last], np.nan_to_num(self._cog[a:b][last])
            self.last_t[who] = t
            self.last_xy[who] = zxy[who]
        recent = (t - self.last_t) <= cfg.max_coast
        cv = self.coverage
        lx, ly = self.last_xy[:, 0], self.last_xy[:, 1]
        inside = (
            recent[None, :]
            & (lx[None, :] >= cv[:, 0:1])
            & (lx[None, :] <= cv[:, 1:2])
            & (ly[None, :] >= cv[:, 2:3])
            & (ly[None, :] <= cv[:, 3:4])
        )  # (L, n)
        z = np.broadcast_to(zxy, (self.n_filters, n, 2)).copy()
        if cfg.radar_noise is not None:
            for l in range(self.n_filters):
                z[l] = zxy + self.rng.normal(0.0, cfg.radar_noise, size=zxy.shape)
        seen = np.broadcast_to(measured, (self.n_filters, n)).copy()
        for f in cfg.faults:
            if f.sensor and f.active(t):
                self._sensor_fault(f, z, seen, sog, cog)
        self.k += 1
        return CycleReports(k, t, seen, z, sog, cog, inside)

    def _sensor_fault(
        self, f: ReplayFault, z: Array, seen: npt.NDArray[np.bool_], sog: Array, cog: Array
    ) -> None:
        """Sensor fault ``f`` on the plots ``z`` (L, n, 2) and report flags ``seen`` (L, n) of
        the cells that use the sensor: every cell with one shared feed, else cell f's radar."""
        cells = slice(None) if self.cfg.radar_noise is None else slice(f.filter_id, f.filter_id + 1)
        if f.param == "bias_x":
            z[cells, :, 0] += f.factor
        elif f.param == "bias_y":
            z[cells, :, 1] += f.factor
        elif f.param == "latency":
            # the report is taken as the cycle's end, but describes the ship f.factor s before
            z[cells, :, 0] -= sog * np.cos(cog) * f.factor
            z[cells, :, 1] -= sog * np.sin(cog) * f.factor
        else:  # dropout: each report lost with probability f.factor
            lost = self.rng.random(seen[cells].shape) < f.factor
            seen[cells] &= ~lost

    def step(self) -> ReplayStep:
        """The next cycle's batches (module docstring)."""
        cfg = self.cfg
        rep = self.next_reports()
        k, t, sog, cog, inside = rep.k, rep.t, rep.sog, rep.cog, rep.inside
        out: list[EstimateArrays] = []
        for l in range(self.n_filters):
            z, measured = rep.z[l], rep.measured[l]
            trk = self._tracker(l, t)
            cont = np.nonzero(self.active[l] & inside[l])[0]
            self.active[l] &= inside[l]
            if cont.size:
                xn, pn, o = trk.step(self.x[l, cont], self.p[l, cont], z[cont], measured[cont])
                self.x[l, cont], self.p[l, cont] = xn, pn
                self.age[l, cont] += 1
                out.append(
                    EstimateArrays(
                        fleet=cfg.fleet,
                        filter_id=l,
                        step=k,
                        time=t,
                        ship_ids=self.ids[cont].astype(np.int64),
                        track_age=self.age[l, cont].copy(),
                        y_pred=o.y_pred,
                        innovation=o.innovation,
                        innovation_cov=o.innovation_cov,
                        u=np.zeros((cont.size, 0)),
                        z=o.z,
                        measured=measured[cont].copy(),
                    )
                )
            else:
                out.append(_empty(cfg.fleet, l, k, t))
            new = np.nonzero(~self.active[l] & inside[l] & measured)[0]
            if new.size:
                x0, p0 = trk.initial(z[new], sog[new], cog[new])
                xn, fj = trk.transition(x0)
                self.x[l, new] = xn
                self.p[l, new] = fj @ p0 @ np.swapaxes(fj, 1, 2) + trk.q
                self.age[l, new] = 0
                self.active[l, new] = True
        return ReplayStep(k, t, out)

    def summary(self) -> dict[str, Any]:
        """What the reader dropped, and the traffic's size."""
        return {
            "rows": self.reports.rows,
            "reports": self.reports.n,
            "vessels": int(self.ids.size),
            "dropped": dict(self.reports.dropped),
            "cycles": self.n_steps,
            "grid": f"{self.grid.rows}x{self.grid.cols}",
            "cell_size_m": round(self.grid.cell_size, 1),
            "geodetic": self.geodetic.model_dump(),
        }


def _empty(fleet: str, l: int, k: int, t: float) -> EstimateArrays:
    return EstimateArrays(
        fleet=fleet,
        filter_id=l,
        step=k,
        time=t,
        ship_ids=np.zeros(0, np.int64),
        track_age=np.zeros(0, np.int64),
        y_pred=np.zeros((0, 2)),
        innovation=np.zeros((0, 2)),
        innovation_cov=np.zeros((0, 2, 2)),
        u=np.zeros((0, 0)),
        z=np.zeros((0, 2)),
        measured=np.zeros(0, bool),
    )
