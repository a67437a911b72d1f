"""A mixed fleet: ships, hovercraft and H-infinity-controlled USVs on one grid of filters.

``fdi demo --vessels mixed`` and ``fleet-sim run --vessels mixed`` run it. Pure computation
(no I/O), with the interface of :class:`vessel_sim.fleet.Fleet`.

Composition, on the grid of C cells of the fleet's :class:`~vessel_sim.fleet.FleetConfig`:

- the ships of :class:`~vessel_sim.fleet.Fleet` (3-DOF supply vessels, feedback
  linearisation with bias compensation, Eq. 10.18), local filters 0 ... C-1;
- ``hovercraft`` underactuated vessels of Eq. 10.119 under flatness-based control with
  dynamic extension (Eqs. 10.84-10.104, :class:`~vessel_sim.control.flatness.FlatnessController`,
  safe start and singularity guard), local filters C ... 2C-1;
- ``usvs`` vessels of the same model under nonlinear H-infinity control, the Riccati equation
  solved at every step (Eqs. 10.117-10.145, :class:`~vessel_sim.control.hinf.HInfinityController`),
  local filters 2C ... 3C-1.

Each cell runs one local filter per vessel class, as a tracker runs one motion model per
target class: the ships' filters the ship model, the hovercraft's an EKF of the USV model
(:class:`~fdi_service.models.kalman.GridKalmanFilters` with ``model="usv"``, its one
parameter beta = d22 / m22), the USVs' an H-infinity Kalman filter of that model
(Eqs. 10.158-10.159, ``theta`` = ``hinf_theta``). Every filter publishes the same
EstimateBatch, the USVs' input as [tau_u, 0, tau_r] [m/s^2, -, rad/s^2]; the monitor sees 3C
filters, each class's vessels tracked by that class's filters only, and tests them all alike.
Vessel ids: the ships first, then the hovercraft, then the USVs.

The USVs' controllers act once per sampling period (zero-order hold over Ts, like the
ships'), with gains slow enough for that: the flatness controller's poles at ``flat_lambda``,
the H-infinity controller's input weight ``hinf_r``. Their true motion gets random surge and
yaw accelerations (``accel_noise``); their sensors are the cells' sensors of the ships.
The controllers run per vessel (the chapter's scalar control laws): 0.2 ms per vessel and
step for the flatness controller, 2 ms for the H-infinity one (a 6x6 Riccati equation per
vessel and step, with its checks), fine for tens of such vessels; the ships and every filter
bank stay vectorised.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np
import numpy.typing as npt

from fdi_service.models.kalman import FilterOutput, GridKalmanFilters
from fdi_service.models.ship import wrap_angle
from fdi_service.models.usv import flat_reference, usv_jacobians, usv_parameters, usv_rk4
from fdi_service.schema import FaultAck, FaultCommand, FilterDescriptor

from .control.flatness import FlatnessController
from .control.hinf import HInfinityController, RiccatiInfeasible, smallest_rho
from .faults import FaultSchedule
from .fleet import (
    Fleet,
    FleetConfig,
    StepResult,
    acceleration_noise,
    estimate_batches,
    not_a_model_fault,
    schedule_fault,
)
from .references import make_paths

log = logging.getLogger(__name__)
Array = npt.NDArray[np.float64]
UsvKind = Literal["hovercraft", "usv"]


@dataclass(frozen=True)
class MixedConfig:
    """The underactuated vessels of a mixed fleet (SI units)."""

    hovercraft: int = 4
    usvs: int = 4
    #: sway damping of both classes, beta = d22 / m22 [1/s]
    beta: float = 0.2
    #: closed-loop pole of the flatness controller [1/s]
    flat_lambda: float = 0.05
    #: input weight of the H-infinity controller (state weight I)
    hinf_r: float = 1e4
    #: robustness level theta of the USVs' local H-infinity Kalman filters (0: EKFs)
    hinf_theta: float = 0.1
    #: standard deviations of the random surge and yaw accelerations [m/s^2, rad/s^2]
    accel_noise: tuple[float, float] = (1e-3, 1e-5)
    #: integration substeps of the true motion per sampling period
    substeps: int = 4


@dataclass(frozen=True)
class GroupStep:
    """One period of a :class:`UsvGroup`: true pose, body velocity, reference pose (n, 3);
    the cells' measurements z (C, n, 3) and coverage (C, n); what the filters published; the
    published input [tau_u, 0, tau_r] (n, 3)."""

    eta: Array
    nu: Array
    eta_ref: Array
    z: Array
    coverage: npt.NDArray[np.bool_]
    out: FilterOutput
    u: Array


class UsvGroup:
    """``n`` underactuated vessels of one controller class and their C local EKFs."""

    def __init__(
        self, kind: UsvKind, n: int, cfg: FleetConfig, mix: MixedConfig, seed: int
    ) -> None:
        self.kind, self.n, self.cfg, self.mix = kind, n, cfg, mix
        self.rng = np.random.default_rng(seed)
        self.flat: list[FlatnessController] = []
        self.hinf: list[HInfinityController] = []
        grid = cfg.grid
        half = 0.5 * min(cfg.rows, cfg.cols) * cfg.cell_size
        self.paths = make_paths(
            cfg.path, n, centre=grid.centre, size=0.8 * half, speed=cfg.speed_range, rng=self.rng
        )
        self.nominal = usv_parameters(mix.beta)
        self.faults = FaultSchedule(self.nominal, grid.n_cells)
        self.filters = GridKalmanFilters(
            [self.nominal] * grid.n_cells,
            n,
            self.process_noise(),
            cfg.measurement_noise(),
            cfg.ts,
            engine="numpy",
            model="usv",
            theta=mix.hinf_theta if kind == "usv" else 0.0,
        )
        self.filter_kind = "hinf-kf-usv" if kind == "usv" and mix.hinf_theta > 0 else "ekf-usv"
        self._r_chol = np.linalg.cholesky(cfg.measurement_noise())
        ref = self.reference(0.0)
        self.x = ref.copy()
        flat = self.paths.flat_outputs(0.0)
        if kind == "hovercraft":
            self.flat = [FlatnessController(beta=mix.beta, lam=mix.flat_lambda) for _ in range(n)]
            for i, c in enumerate(self.flat):
                c.start(self.x[i], flat[1, i], flat[2, i])  # S(0) > 0 (Eq. 10.82)
        elif n:
            a, b = usv_jacobians(self.x[0], mix.beta)
            rho = 1.5 * smallest_rho(a, b, np.eye(6), np.eye(6), mix.hinf_r)
            self.hinf = [
                HInfinityController(beta=mix.beta, r=mix.hinf_r, rho=rho) for _ in range(n)
            ]
        #: steps where a USV's Riccati equation had no feasible solution and its last gain held
        self.riccati_holds = 0

    def process_noise(self) -> Array:
        """Q of the USV EKF: the random accelerations, piecewise constant over Ts."""
        a_u, a_r = self.mix.accel_noise
        return acceleration_noise(a_u, a_r, self.cfg.ts)

    def reference(self, t: float) -> Array:
        """The reference states (n, 6) from the flat outputs at t [s]."""
        p = self.paths.flat_outputs(t, 3)
        return np.asarray(flat_reference(p[0], p[1], p[2], p[3], self.mix.beta))

    def control(self, t: float) -> Array:
        """[tau_u, tau_r] (n, 2) of every vessel's controller at t, from the true state."""
        tau = np.zeros((self.n, 2))
        if self.kind == "hovercraft":
            flat = self.paths.flat_outputs(t, 4)
            for i, c in enumerate(self.flat):
                ref = (flat[0, i], flat[1, i], flat[2, i], flat[3, i], flat[4, i])
                tau[i] = c.control(self.x[i], ref, self.cfg.ts)
        else:
            x_ref = self.reference(t)
            for i, h in enumerate(self.hinf):
                try:
                    tau[i] = h.control(self.x[i], x_ref[i])
                except RiccatiInfeasible as exc:
                    # a sharp turn where no rho up to rho_max is feasible: one vessel's step
                    # must not stop the fleet; hold its last gain, count and log it
                    if self.riccati_holds == 0:
                        log.warning("USV %d at t = %g s: %s; holding its last gain", i, t, exc)
                    self.riccati_holds += 1
                    tau[i] = h.hold(self.x[i], x_ref[i])
        return tau

    def step(self, k: int) -> GroupStep:
        """Measure, control, filter and move over period k."""
        cfg, t = self.cfg, k * self.cfg.ts
        for l in self.faults.changed_at(k):
            self.filters.set_parameters(l, self.faults.parameters(l, k))
        nl = cfg.grid.n_cells
        z = self.x[None, :, 0:3] + self.rng.standard_normal((nl, self.n, 3)) @ self._r_chol.T
        z[..., 2] = wrap_angle(z[..., 2])
        tau = self.control(t)
        u_pub = np.stack([tau[:, 0], np.zeros(self.n), tau[:, 1]], axis=1)
        coverage = cfg.grid.covers(self.x[:, 0:2])
        out = self.filters.step(z, u_pub, coverage)
        eta, nu, eta_ref = self.x[:, 0:3].copy(), self.x[:, 3:6].copy(), self.reference(t)[:, :3]
        w = self.rng.standard_normal((self.n, 2)) * np.asarray(self.mix.accel_noise)
        h = cfg.ts / self.mix.substeps
        for _ in range(self.mix.substeps):
            self.x = usv_rk4(self.x, tau + w, self.mix.beta, h)
        return GroupStep(eta, nu, eta_ref, z, coverage, out, u_pub)


class MixedFleet:
    """Ships, hovercraft and USVs on one grid (module docstring); the Fleet interface."""

    def __init__(self, cfg: FleetConfig, mix: MixedConfig | None = None) -> None:
        self.cfg, self.mix = cfg, mix or MixedConfig()
        self.ships = Fleet(cfg)
        self.grid = self.ships.grid
        self.groups = [
            UsvGroup("hovercraft", self.mix.hovercraft, cfg, self.mix, cfg.seed + 101),
            UsvGroup("usv", self.mix.usvs, cfg, self.mix, cfg.seed + 202),
        ]
        c = self.grid.n_cells
        self.n_filters = c * (1 + len(self.groups))
        self.n_vessels = cfg.ships + sum(g.n for g in self.groups)
        #: (first filter id, first vessel id) of each group
        self.offsets = [
            (c * (j + 1), cfg.ships + sum(g.n for g in self.groups[:j])) for j in range(2)
        ]

    @property
    def step_index(self) -> int:
        return self.ships.step_index

    def descriptors(self) -> list[FilterDescriptor]:
        ships = [
            d.model_copy(update={"n_filters": self.n_filters}) for d in self.ships.descriptors()
        ]
        out = list(ships)
        for g, (f0, _) in zip(self.groups, self.offsets, strict=True):
            for d in ships:
                out.append(
                    d.model_copy(
                        update={
                            "filter_id": f0 + d.filter_id,
                            "model_kind": "usv",
                            "filter_kind": f"{g.filter_kind} ({g.kind})",
                            "parameters": g.nominal.as_dict(),
                            "process_noise": g.process_noise().tolist(),
                        }
                    )
                )
        return out

    def inject(self, cmd: FaultCommand) -> FaultAck:
        """Schedule a fault in any of the 3C filters (the USVs' filters: d22, i.e. beta)."""
        c = self.grid.n_cells
        if cmd.kind != "param" or cmd.filter_id is None:
            return not_a_model_fault(cmd)
        if cmd.fleet != self.cfg.fleet or cmd.filter_id < c:
            return self.ships.inject(cmd)
        j = cmd.filter_id // c - 1
        if j >= len(self.groups):
            return FaultAck(
                accepted=False, message=f"no filter {cmd.filter_id}: the fleet has {self.n_filters}"
            )
        if cmd.param != "d22":
            return FaultAck(
                accepted=False,
                command=cmd,
                message=f"filter {cmd.filter_id} runs the USV model (Eq. 10.119), whose one "
                f"parameter is beta = d22 / m22: choose param d22, not {cmd.param}",
            )
        g = self.groups[j]
        return schedule_fault(
            g.faults, cmd, cmd.filter_id - c * (j + 1), self.step_index, self.cfg.ts,
            f"{g.kind} beta",
        )  # fmt: skip

    def step(self) -> StepResult:
        k = self.step_index
        r = self.ships.step()
        c, n_all = self.grid.n_cells, self.n_vessels
        eta, nu, eta_ref = np.zeros((n_all, 3)), np.zeros((n_all, 3)), np.zeros((n_all, 3))
        z = np.zeros((self.n_filters, n_all, 3))
        coverage = np.zeros((self.n_filters, n_all), bool)
        u = np.zeros((n_all, 3))
        ns = self.cfg.ships
        eta[:ns], nu[:ns], eta_ref[:ns], u[:ns] = r.eta, r.nu, r.eta_ref, r.u
        z[:c, :ns], coverage[:c, :ns] = r.z, r.coverage
        estimates = list(r.estimates)
        for g, (f0, v0) in zip(self.groups, self.offsets, strict=True):
            sl = slice(v0, v0 + g.n)
            gs = g.step(k)
            eta[sl], nu[sl], eta_ref[sl], u[sl] = gs.eta, gs.nu, gs.eta_ref, gs.u
            z[f0 : f0 + c, sl], coverage[f0 : f0 + c, sl] = gs.z, gs.coverage
            estimates += estimate_batches(
                self.cfg.fleet, k, r.time, gs.out, gs.u, gs.z, first_filter=f0, first_ship=v0
            )
        return StepResult(k, r.time, estimates, eta, nu, eta_ref, z, u, coverage)
