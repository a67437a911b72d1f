"""The model kinds a filter descriptor may name (``FilterDescriptor.model_kind``), one class each.

A model kind says what the monitor can do with a filter beyond its innovations:

- ``parameters``: the physical parameters its descriptor carries (SI units);
- ``twin_bank``: the filter step that the physical-parameter test runs as twins of the filter
  (:mod:`fdi_service.models.twins`), or None where the kind has no such test;
- ``linearised``: its discrete model linearised at a straight cruise, from which the exact
  ARMAX form of the filter is derived (:mod:`fdi_service.core.armax`), or None;
- ``noise_twins``: copies of the filter with its Q or R scaled, which name and size a
  mistuning the tuning test finds (:mod:`fdi_service.models.noise_twins`), or None.

:data:`MODEL_KINDS` is the registry; :func:`model_kind` looks a name up. A new kind is a
new class here and a new entry of the schema's ``KIND_SPECS`` and ``model_kind``; the monitor
asks the kind, never compares names. The kinematic kinds (``cv``, ``ct``) and ``linear`` have
neither physical twins nor an ARMAX cross-check: their filters are monitored by the bank,
tuning and consistency tests on the outputs they declare; ``cv`` and ``ct`` have noise twins.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Protocol

import numpy as np
import numpy.typing as npt

from ..schema import KIND_SPECS, PHYSICAL_PARAMETERS, FilterDescriptor
from .kinematic import KinematicTracker
from .noise_twins import NoiseTwins, kinematic_twins, ship_twins
from .ship import ShipParameters, rk4_step
from .twins import TwinBank

Array = npt.NDArray[np.float64]

__all__ = [
    "MODEL_KINDS",
    "Ct",
    "Cv",
    "Linear",
    "LinearModel",
    "ModelKind",
    "Ship3Dof",
    "Usv",
    "model_kind",
]


@dataclass(frozen=True)
class LinearModel:
    """x(k+1) = A x(k) + B u(k) + w, y = C x + v; Cov(w) = Q, Cov(v) = R (one step Ts)."""

    a: Array
    b: Array
    c: Array
    q: Array
    r: Array


class ModelKind(Protocol):
    """What the monitor needs of a descriptor's model kind (module docstring)."""

    name: ClassVar[str]
    parameters: ClassVar[tuple[str, ...]]
    #: the bank's bounded-influence quantile when MonitorConfig.bank_clip is not set (1: off)
    bank_clip: ClassVar[float]
    #: whether the tests' V follows each window's track lengths by default
    #: (MonitorConfig.traffic_variance, core.lsa.between_tracks)
    unlike_tracks: ClassVar[bool]
    #: the bank's track-level bounded-influence quantile (MonitorConfig.bank_track_clip;
    #: 1: off)
    bank_track_clip: ClassVar[float]

    def twin_bank(self, d: FilterDescriptor, params: tuple[str, ...]) -> TwinBank | None: ...

    def linearised(self, d: FilterDescriptor, surge_speed: float) -> LinearModel | None: ...

    def noise_twins(self, d: FilterDescriptor) -> NoiseTwins | None: ...


class Ship3Dof:
    """The 3-DOF ship of Eqs. 10.12-10.17 (:mod:`fdi_service.models.ship`); input: the
    earth-frame force [N, N, N m]; parameters m11 ... d33."""

    name: ClassVar[str] = "ship3dof"
    parameters: ClassVar[tuple[str, ...]] = PHYSICAL_PARAMETERS
    bank_clip: ClassVar[float] = 1.0
    unlike_tracks: ClassVar[bool] = False
    bank_track_clip: ClassVar[float] = 1.0

    def twin_bank(self, d: FilterDescriptor, params: tuple[str, ...]) -> TwinBank:
        """The nominal twin and one per parameter in ``params`` (a relative step each)."""
        return TwinBank(
            _ship(d), params, np.asarray(d.process_noise), np.asarray(d.measurement_noise), d.ts
        )

    def noise_twins(self, d: FilterDescriptor) -> NoiseTwins:
        """Twins with the descriptor's Q or R scaled (the compiled kernel)."""
        return ship_twins(
            _ship(d), np.asarray(d.process_noise), np.asarray(d.measurement_noise), d.ts
        )

    def linearised(self, d: FilterDescriptor, surge_speed: float) -> LinearModel:
        """The discrete model at a straight cruise, heading 0.

        Operating point: surge ``surge_speed`` [m/s], no sway or yaw rate, the input that
        holds it (u = D nu). A (6, 6) is the exact Jacobian of the filter's RK4 step, B (6, 3)
        central differences, C = [I 0] (3, 6); Q (6, 6) and R (3, 3) the descriptor's.
        """
        p = _ship(d)
        m_inv, dmp = p.model_matrices()
        x0 = np.array([0.0, 0.0, 0.0, surge_speed, 0.0, 0.0])
        u0 = dmp @ x0[3:]
        _, a = rk4_step(x0, u0, m_inv, dmp, d.ts, with_jacobian=True)
        assert a is not None
        b = np.zeros((6, 3))
        for j, du in enumerate(1e-3 * np.maximum(np.abs(np.diag(p.mass_matrix())), 1.0)):
            e = np.zeros(3)
            e[j] = du
            hi, _ = rk4_step(x0, u0 + e, m_inv, dmp, d.ts)
            lo, _ = rk4_step(x0, u0 - e, m_inv, dmp, d.ts)
            b[:, j] = (hi - lo) / (2 * du)
        c = np.hstack([np.eye(3), np.zeros((3, 3))])
        return LinearModel(a, b, c, np.asarray(d.process_noise), np.asarray(d.measurement_noise))


class Usv:
    """The underactuated vessel of Eq. 10.119 (:mod:`fdi_service.models.usv`); input
    [tau_u, 0, tau_r] [m/s^2, -, rad/s^2]. No twins and no ARMAX cross-check yet: its filters
    are monitored by the bank and the consistency tests."""

    name: ClassVar[str] = "usv"
    parameters: ClassVar[tuple[str, ...]] = PHYSICAL_PARAMETERS
    bank_clip: ClassVar[float] = 1.0
    unlike_tracks: ClassVar[bool] = False
    bank_track_clip: ClassVar[float] = 1.0

    def twin_bank(self, d: FilterDescriptor, params: tuple[str, ...]) -> None:
        return None

    def linearised(self, d: FilterDescriptor, surge_speed: float) -> None:
        return None

    def noise_twins(self, d: FilterDescriptor) -> None:
        return None


class _Kinematic:
    """A filter with no ship model: its bank and consistency tests run on its innovations;
    no twins and no ARMAX cross-check."""

    name: ClassVar[str] = ""
    parameters: ClassVar[tuple[str, ...]] = ()
    #: recorded traffic is heavy-tailed: bounded influence (core.surrogate.clip_scores)
    bank_clip: ClassVar[float] = 0.99
    #: and its ships are unlike (anchored, ferries, RIBs): each track has a mean of its own
    unlike_tracks: ClassVar[bool] = True
    #: and one unusual ship must not make an alarm (core.lsa.cap_tracks)
    bank_track_clip: ClassVar[float] = 0.999

    def twin_bank(self, d: FilterDescriptor, params: tuple[str, ...]) -> None:
        return None

    def linearised(self, d: FilterDescriptor, surge_speed: float) -> None:
        return None

    def noise_twins(self, d: FilterDescriptor) -> NoiseTwins | None:
        """Twins of the descriptor's tracker (cv, ct; measuring x, y and optionally the
        course) with its Q or R scaled; None for another kind or other outputs."""
        outs = d.output_channels
        if self.name not in ("cv", "ct") or outs[:2] != ("x", "y") or len(outs) > 3:
            return None
        if len(outs) == 3 and outs[2] != "course":
            return None
        tracker = KinematicTracker(
            self.name,
            d.ts,
            np.asarray(d.process_noise),
            np.asarray(d.measurement_noise),
            course=len(outs) == 3,
        )
        return kinematic_twins(tracker)


class Cv(_Kinematic):
    """Nearly constant velocity (:mod:`fdi_service.models.kinematic`); no input; parameter
    accel_psd, the white-acceleration intensity [m^2/s^3]."""

    name: ClassVar[str] = "cv"
    parameters: ClassVar[tuple[str, ...]] = KIND_SPECS["cv"].parameters


class Ct(_Kinematic):
    """Coordinated turn (:mod:`fdi_service.models.kinematic`); no input; parameters
    accel_psd [m^2/s^3] and turn_psd [rad^2/s^3]."""

    name: ClassVar[str] = "ct"
    parameters: ClassVar[tuple[str, ...]] = KIND_SPECS["ct"].parameters


class Linear(_Kinematic):
    """Any linear-Gaussian filter, its F, H, B in the descriptor's ``linear``."""

    name: ClassVar[str] = "linear"


def _ship(d: FilterDescriptor) -> ShipParameters:
    return ShipParameters(**{q: d.parameters[q] for q in PHYSICAL_PARAMETERS})


MODEL_KINDS: dict[str, ModelKind] = {k.name: k for k in (Ship3Dof(), Usv(), Cv(), Ct(), Linear())}


def model_kind(name: str) -> ModelKind:
    """The registered kind ``name`` (KeyError names the known ones)."""
    try:
        return MODEL_KINDS[name]
    except KeyError:
        raise KeyError(f"unknown model kind {name!r}; known: {sorted(MODEL_KINDS)}") from None
