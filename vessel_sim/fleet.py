"""The fleet simulation: ships, controllers, disturbances, sensors, grid filters and faults.

Pure computation (no I/O): :meth:`Fleet.step` advances one sampling period and returns what
each local filter publishes, as :class:`fdi_service.schema.EstimateArrays`.

Per step k (t = k Ts):

1. each cell's own sensor measures every ship: z_l = eta + v_l, v_l ~ N(0, R) independent per
   filter and ship, heading wrapped; with ``shared_sensors`` one sensor feeds every filter
   (z_l = z, the chapter's setting, docs/corrections.md);
2. the local filters update with z_l and predict with the earth-frame input u*(k) = tau*(k) +
   d_hat(k), the force the ship reports (control plus its own bias estimate);
3. the real ship moves over [k, k+1) under tau*(k) + d(k) + w(k): bias d is a slowly varying
   earth-frame force (a constant per ship plus a Gauss-Markov variation: current and wind),
   w a random body-frame force; the ship's bias estimate d_hat is a first-order lag of d (a
   disturbance observer of that bandwidth).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from fdi_service.models.kalman import FilterOutput, GridKalmanFilters
from fdi_service.models.ship import (
    CYBERSHIP_II,
    SUPPLY_VESSEL,
    ShipParameters,
    rk4_step,
    rotation,
    wrap_angle,
)
from fdi_service.schema import (
    SCHEMA_VERSION,
    SENSOR_FAULT_KINDS,
    EstimateArrays,
    FaultAck,
    FaultCommand,
    FilterDescriptor,
)
from fdi_service.schema import Grid as GridModel

from .control.feedback_linearization import FeedbackLinearizingController
from .faults import NOISE_KINDS, Fault, FaultSchedule, SensorFault
from .filters import LocalFilterBank
from .filters.grid_pf import GridParticleFilters
from .grid import Grid
from .models.actuators import ActuatorModel
from .references import make_paths

Array = npt.NDArray[np.float64]


@dataclass(frozen=True)
class FleetConfig:
    """Everything that defines a simulated fleet (SI units; angles [rad])."""

    fleet: str = "default"
    ships: int = 8
    rows: int = 2
    cols: int = 2
    cell_size: float = 1000.0
    path: str = "eight"
    seed: int = 0
    ts: float = 1.0
    vessel: ShipParameters = SUPPLY_VESSEL
    sigma_pos: float = 1.0
    sigma_psi: float = float(np.deg2rad(0.2))
    force_noise: tuple[float, float, float] = (4.0e3, 4.0e3, 2.0e5)
    bias_mean_sd: tuple[float, float, float] = (1.0e4, 1.0e4, 1.0e6)
    bias_sd: tuple[float, float, float] = (1.0e3, 1.0e3, 1.0e5)
    bias_tau: float = 600.0
    observer_tau: float = 20.0
    substeps: int = 4
    shared_sensors: bool = False
    #: route the commanded force through the actuator model (10.11): allocation, saturation
    actuators: bool = False
    #: the local filters: Kalman filters (10.161-10.162) or particle filters (10.29-10.38)
    local_filter: Literal["kf", "pf"] = "kf"
    n_particles: int = 1000
    speed_range: tuple[float, float] = (1.0, 1.8)
    controller_omega: float = 0.05

    @classmethod
    def for_vessel(cls, vessel: str, **kw: object) -> FleetConfig:
        """A fleet of ``supply`` vessels (the defaults) or of ``cybership2`` model ships.

        CyberShip II (1:70) gets the supply vessel's setting Froude-scaled (lengths 1/70,
        speeds and times 1/sqrt(70), forces in proportion to the masses): 15 m cells, 1.5 cm
        position noise, 0.12-0.22 m/s cruise. The sampling period stays 1 s.
        """
        if vessel == "supply":
            return cls(**kw)  # type: ignore[arg-type]
        if vessel != "cybership2":
            raise ValueError(f"unknown vessel {vessel!r}; choose supply or cybership2")
        base, p = SUPPLY_VESSEL, CYBERSHIP_II
        f_xy, f_psi = p.m11 / base.m11, p.m33 / base.m33
        k = float(np.sqrt(70.0))
        scaled: dict[str, object] = dict(
            vessel=p,
            cell_size=15.0,
            sigma_pos=0.015,
            force_noise=(4.0e3 * f_xy, 4.0e3 * f_xy, 2.0e5 * f_psi),
            bias_mean_sd=(1.0e4 * f_xy, 1.0e4 * f_xy, 1.0e6 * f_psi),
            bias_sd=(1.0e3 * f_xy, 1.0e3 * f_xy, 1.0e5 * f_psi),
            bias_tau=600.0 / k,
            observer_tau=20.0 / k,
            speed_range=(1.0 / k, 1.8 / k),
            controller_omega=0.05 * k,
        )
        return cls(**{**scaled, **kw})  # type: ignore[arg-type]

    @property
    def grid(self) -> Grid:
        w, h = self.cols * self.cell_size, self.rows * self.cell_size
        return Grid(
            rows=self.rows,
            cols=self.cols,
            cell_size=self.cell_size,
            origin=(-0.5 * w, -0.5 * h),
            margin=self.cell_size,
            spread=0.75 * self.cell_size,
        )

    def measurement_noise(self) -> Array:
        return np.diag([self.sigma_pos**2, self.sigma_pos**2, self.sigma_psi**2])

    def process_noise(self) -> Array:
        """Q for the filters: the random force as a piecewise-constant acceleration over Ts."""
        p = self.vessel
        a_xy = max(self.force_noise[0] / p.m11, self.force_noise[1] / p.m22)
        return acceleration_noise(a_xy, self.force_noise[2] / p.m33, self.ts)


def acceleration_noise(a_xy: float, a_psi: float, ts: float) -> Array:
    """Q (6, 6) of [position, heading, their rates] for random accelerations a_xy [m/s^2]
    and a_psi [rad/s^2] held over each period ts [s] (the discrete white-noise acceleration
    model: a^2 ts^4/4, a^2 ts^3/2, a^2 ts^2 per axis)."""
    q = np.zeros((6, 6))
    for i, a in ((0, a_xy), (1, a_xy), (2, a_psi)):
        q[i, i] = a * a * ts**4 / 4
        q[i, i + 3] = q[i + 3, i] = a * a * ts**3 / 2
        q[i + 3, i + 3] = a * a * ts**2
    return q


def estimate_batches(
    fleet: str,
    k: int,
    t: float,
    out: FilterOutput,
    u: Array,
    z: Array,
    *,
    first_filter: int = 0,
    first_ship: int = 0,
) -> list[EstimateArrays]:
    """What each of a bank's filters publishes at step k, time t [s]: the ships it tracked
    (ids from ``first_ship``), its outputs, the inputs u (n, 3) and its measurements z
    (L, n, 3); filter ids from ``first_filter``."""
    batches = []
    for l in range(out.tracked.shape[0]):
        sel = np.nonzero(out.tracked[l])[0]
        batches.append(
            EstimateArrays(
                fleet=fleet,
                filter_id=first_filter + l,
                step=k,
                time=t,
                ship_ids=(first_ship + sel).astype(np.int64),
                track_age=out.track_age[l, sel],
                y_pred=out.y_pred[l, sel],
                innovation=out.innovation[l, sel],
                innovation_cov=out.innovation_cov[l, sel],
                u=u[sel],
                z=z[l, sel],
            )
        )
    return batches


def not_a_model_fault(cmd: FaultCommand, why: str = "") -> FaultAck:
    """The answer to a fault these filters cannot take: of another kind than a model
    parameter, unless ``why`` says otherwise."""
    return FaultAck(
        accepted=False,
        command=cmd,
        message=why
        or f"these filters take model-parameter faults (kind param), not {cmd.kind}: Q, R "
        f"and sensor faults are the ship fleet's (fleet-sim run) and the replay's",
    )


def schedule_fault(
    faults: FaultSchedule,
    cmd: FaultCommand,
    index: int,
    now: int,
    ts: float,
    what: str,
    *,
    n_sensors: int = 0,
) -> FaultAck:
    """Add ``cmd`` to ``faults`` as a fault of its filter (or sensor) number ``index`` there,
    at step ``now``: ``at``/``end`` are simulated times [s] (None = from now, no end), a
    start in the past is now; the acknowledgement says "filter L: <what> +x % from step S"
    (a parameter; ``what`` its name) or "<target>: <kind and size> from step S"."""
    start = max(now if cmd.at is None else int(np.ceil(cmd.at / ts)), now)
    end = None if cmd.end is None else int(np.ceil(cmd.end / ts))
    try:
        if end is not None and end <= start:
            raise ValueError(f"end step {end} is not after start {start}")
        if cmd.kind in SENSOR_FAULT_KINDS:
            faults.add_sensor(SensorFault(index, cmd.kind, cmd.change, start, end), n_sensors)
            text = f"{cmd.target}: {cmd.what}"
        elif cmd.kind == "param":
            assert cmd.param is not None
            faults.add(Fault(index, cmd.param, cmd.change, start, end))
            text = f"{cmd.target}: {what} {cmd.change * 100:+.3g} %"
        else:
            faults.add(Fault(index, cmd.kind, cmd.change, start, end))
            text = f"{cmd.target}: {cmd.what}"
    except ValueError as exc:
        return FaultAck(accepted=False, message=str(exc), command=cmd)
    return FaultAck(
        accepted=True,
        command=cmd,
        start_step=start,
        message=f"{text} from step {start}" + ("" if end is None else f" to step {end}"),
    )


def reported_poses(history: Array, latency: float, ts: float) -> Array:
    """The poses (n, 3) reported with ``latency`` [s]: the pose history (H, n, 3), oldest
    first, the last the current one, interpolated linearly between steps (heading along its
    shortest arc); the oldest where the history is shorter."""
    lag = latency / ts
    back = min(int(np.floor(lag)), history.shape[0] - 1)
    frac = 0.0 if back == history.shape[0] - 1 else lag - np.floor(lag)
    newer = history[-1 - back]
    older = history[max(-2 - back, -history.shape[0])]
    d = older - newer
    d[:, 2] = wrap_angle(d[:, 2])
    out = newer + frac * d
    out[:, 2] = wrap_angle(out[:, 2])
    return np.asarray(out, dtype=np.float64)


#: the longest reporting latency the simulator keeps the pose history for [steps]
MAX_LATENCY_STEPS = 10_000


@dataclass(frozen=True)
class StepResult:
    step: int
    time: float
    estimates: list[EstimateArrays]
    eta: Array
    nu: Array
    eta_ref: Array
    z: Array  # (L, n, 3) every filter's measurement [m, rad]
    u: Array  # (n, 3) the published earth-frame input [N, N, N m]
    coverage: npt.NDArray[np.bool_]  # (L, n) which filter covers which ship


class Fleet:
    """A fleet of ships on a grid of local filters (see module docstring)."""

    def __init__(self, cfg: FleetConfig) -> None:
        self.cfg = cfg
        self.grid = cfg.grid
        self.rng = np.random.default_rng(cfg.seed)
        n, nl = cfg.ships, self.grid.n_cells
        half = 0.5 * min(cfg.rows, cfg.cols) * cfg.cell_size
        self.paths = make_paths(
            cfg.path,
            n,
            centre=self.grid.centre,
            size=0.8 * half,
            speed=cfg.speed_range,
            rng=self.rng,
        )
        self.m = cfg.vessel.mass_matrix()
        self.m_inv: Array = np.asarray(np.linalg.inv(self.m), float)
        self.d_mat = cfg.vessel.damping_matrix()
        self.controller = FeedbackLinearizingController.critically_damped(
            self.m, self.d_mat, cfg.controller_omega
        )
        eta, eta_dot, _ = self.paths.pose(0.0)
        self.x = np.concatenate([eta, eta_dot], axis=1)
        self.bias_mean = self.rng.normal(0, 1, (n, 3)) * np.asarray(cfg.bias_mean_sd)
        self.bias = self.bias_mean.copy()
        self.bias_hat = self.bias.copy()
        self.faults = FaultSchedule(cfg.vessel, nl)
        self.filters: LocalFilterBank
        if cfg.local_filter == "pf":
            self.filters = GridParticleFilters(
                [cfg.vessel] * nl,
                n,
                cfg.process_noise(),
                cfg.measurement_noise(),
                cfg.ts,
                n_particles=cfg.n_particles,
                seed=cfg.seed + 1,
            )
        else:
            self.filters = GridKalmanFilters(
                [cfg.vessel] * nl, n, cfg.process_noise(), cfg.measurement_noise(), cfg.ts
            )
        self.actuators = ActuatorModel()
        self.actuator_settings = np.zeros((n, 5))
        self.step_index = 0
        self._r_chol = np.linalg.cholesky(cfg.measurement_noise())
        #: the true poses of the last steps, oldest first (kept while a latency needs them)
        self._poses: list[Array] = []
        self._pose_depth = 0

    @property
    def n_filters(self) -> int:
        """Local filters of the fleet: one per grid cell."""
        return self.grid.n_cells

    @property
    def n_vessels(self) -> int:
        return self.cfg.ships

    # ---------------------------------------------------------------- descriptors, faults
    def descriptors(self) -> list[FilterDescriptor]:
        g = self.grid
        centres, bounds = g.cell_centres(), g.coverage_bounds()
        return [
            FilterDescriptor(
                schema_version=SCHEMA_VERSION,
                fleet=self.cfg.fleet,
                filter_id=l,
                n_filters=g.n_cells,
                grid=GridModel(rows=g.rows, cols=g.cols, cell_size=g.cell_size, origin=g.origin),
                cell_centre=(float(centres[l, 0]), float(centres[l, 1])),
                cell_spread=g.spread,
                coverage=(bounds[l, 0], bounds[l, 1], bounds[l, 2], bounds[l, 3]),
                parameters=self.cfg.vessel.as_dict(),
                ts=self.cfg.ts,
                process_noise=self.cfg.process_noise().tolist(),
                measurement_noise=self.cfg.measurement_noise().tolist(),
            )
            for l in range(g.n_cells)
        ]

    def inject(self, cmd: FaultCommand) -> FaultAck:
        """Schedule a fault; ``at``/``end`` are simulated times [s] (None = from now)."""
        if cmd.fleet != self.cfg.fleet:
            return FaultAck(accepted=False, message=f"this simulator runs fleet {self.cfg.fleet!r}")
        if cmd.kind in SENSOR_FAULT_KINDS:
            return self._inject_sensor(cmd)
        assert cmd.filter_id is not None
        if cmd.kind in NOISE_KINDS and not isinstance(self.filters, GridKalmanFilters):
            return not_a_model_fault(
                cmd, "the particle filters take model-parameter faults only (kind param)"
            )
        return schedule_fault(
            self.faults, cmd, cmd.filter_id, self.step_index, self.cfg.ts, str(cmd.param)
        )

    @property
    def n_sensors(self) -> int:
        """The sensors: one per cell, or one shared feed (sensor 0)."""
        return 1 if self.cfg.shared_sensors else self.grid.n_cells

    def _inject_sensor(self, cmd: FaultCommand) -> FaultAck:
        assert cmd.sensor_id is not None
        if cmd.kind == "dropout":
            return not_a_model_fault(
                cmd,
                "the ship filters end a track on a missing report (no predict-only cycle): "
                "dropout is the replay's (fleet-sim replay)",
            )
        if cmd.kind == "latency":
            depth = int(np.ceil(cmd.change / self.cfg.ts)) + 2
            if depth > MAX_LATENCY_STEPS:
                return not_a_model_fault(
                    cmd,
                    f"latency {cmd.change:g} s is more than {MAX_LATENCY_STEPS} steps of "
                    f"{self.cfg.ts:g} s",
                )
            self._pose_depth = max(self._pose_depth, depth)
        return schedule_fault(
            self.faults,
            cmd,
            cmd.sensor_id,
            self.step_index,
            self.cfg.ts,
            cmd.kind,
            n_sensors=self.n_sensors,
        )

    def _sensor_faults(self, z: Array, eta: Array, noise: Array, k: int) -> None:
        """Apply the sensor faults active at step ``k`` to the reports z (L, n, 3) in
        place (``eta`` the true poses, ``noise`` the sensors' noise); keeps the pose history
        a latency needs."""
        if self._pose_depth:
            self._poses.append(eta.copy())
            del self._poses[: -self._pose_depth]
        for f in self.faults.sensors_at(k):
            rows = slice(None) if self.cfg.shared_sensors else slice(f.sensor_id, f.sensor_id + 1)
            if f.kind == "latency":
                late = reported_poses(np.stack(self._poses), f.change, self.cfg.ts)
                z[rows] = late[None] + noise[rows]
            else:
                z[rows, :, ("bias_x", "bias_y", "bias_psi").index(f.kind)] += f.change
        z[..., 2] = wrap_angle(z[..., 2])

    # ---------------------------------------------------------------- the loop
    def step(self) -> StepResult:
        cfg, k = self.cfg, self.step_index
        t = k * cfg.ts
        n, nl = cfg.ships, self.grid.n_cells
        for l in self.faults.changed_at(k):
            self.filters.set_parameters(l, self.faults.parameters(l, k))
            if isinstance(self.filters, GridKalmanFilters):
                self.filters.set_noise(l, *self.faults.noise(l, k))

        noise = self.rng.standard_normal((nl, n, 3)) @ self._r_chol.T
        if cfg.shared_sensors:
            noise[:] = noise[0]
        z = self.x[None, :, 0:3] + noise
        self._sensor_faults(z, self.x[:, 0:3], noise, k)
        eta_d, eta_d_dot, eta_d_ddot = self.paths.pose(t)
        tau_star = self.controller.earth_force(self.x, eta_d, eta_d_dot, eta_d_ddot, self.bias_hat)
        rot = rotation(self.x[:, 2])  # the heading does not change before the ship moves
        eta_now = self.x[:, 0:3].copy()
        nu_now = np.einsum("nji,nj->ni", rot, self.x[:, 3:6])
        force = tau_star
        if cfg.actuators:
            # the actuators produce what they can; the ship reports the force produced
            body = np.einsum("nji,nj->ni", rot, tau_star)
            speed = np.hypot(nu_now[:, 0], nu_now[:, 1])
            self.actuator_settings, produced = self.actuators.allocate(body, speed)
            force = np.einsum("nij,nj->ni", rot, produced)
        u_pub = force + self.bias_hat
        coverage = self.grid.covers(self.x[:, 0:2])
        out = self.filters.step(z, u_pub, coverage)

        estimates = estimate_batches(cfg.fleet, k, t, out, u_pub, z)
        w_body = self.rng.standard_normal((n, 3)) * np.asarray(cfg.force_noise)
        u_true = force + self.bias + np.einsum("nij,nj->ni", rot, w_body)
        h = cfg.ts / cfg.substeps
        for _ in range(cfg.substeps):
            self.x, _j = rk4_step(self.x, u_true, self.m_inv, self.d_mat, h)
        a = np.exp(-cfg.ts / cfg.bias_tau)
        self.bias = (
            self.bias_mean
            + a * (self.bias - self.bias_mean)
            + np.sqrt(1 - a * a) * np.asarray(cfg.bias_sd) * self.rng.standard_normal((n, 3))
        )
        b = np.exp(-cfg.ts / cfg.observer_tau)
        self.bias_hat = b * self.bias_hat + (1 - b) * self.bias
        self.step_index += 1
        return StepResult(k, t, estimates, eta_now, nu_now, eta_d, z, u_pub, coverage)
