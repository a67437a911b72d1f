"""Filter descriptors, ship truth and fault commands (JSON messages)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator

from .base import PHYSICAL_PARAMETERS, ParameterName, _Message, check_fleet_name

__all__ = [
    "Grid",
    "FilterDescriptor",
    "ShipTruth",
    "FaultCommand",
    "FaultAck",
]


# ---------------------------------------------------------------- descriptors
class Grid(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    rows: int = Field(ge=1, le=64)
    cols: int = Field(ge=1, le=64)
    cell_size: float = Field(gt=0, description="Side of a square cell [m]")
    origin: tuple[float, float] = Field(description="South-west corner of the area [m]")


class FilterDescriptor(_Message):
    """What a fusion centre knows of one local filter (JSON)."""

    fleet: str
    filter_id: int = Field(ge=0)
    n_filters: int = Field(ge=1, description="Number of local filters in the fleet's grid")
    grid: Grid
    cell_centre: tuple[float, float] = Field(description="Centre of the filter's cell [m]")
    cell_spread: float = Field(gt=0, description="Spread v of the Gaussian membership [m]")
    coverage: tuple[float, float, float, float] = Field(
        description="Area the filter tracks ships in: x_min, x_max, y_min, y_max [m]"
    )
    model_kind: Literal["ship3dof", "usv"] = Field(
        "ship3dof",
        description="ship3dof: the 3-DOF ship of Eqs. 10.12-10.17 (input: earth-frame force "
        "[N, N, N m]); usv: the underactuated vessel of Eq. 10.119 (input [tau_u, 0, tau_r] "
        "[m/s^2, -, rad/s^2]; parameters M = I, D = diag(0, beta, 0))",
    )
    filter_kind: str = "sdkf-ekf"
    parameters: dict[str, float] = Field(description="Nominal model parameters (SI units)")
    ts: float = Field(gt=0, description="Sampling period Ts [s]")
    process_noise: list[list[float]] = Field(description="Q, 6x6 (SI units)")
    measurement_noise: list[list[float]] = Field(description="R, 3x3 [m^2, rad^2]")

    @field_validator("fleet")
    @classmethod
    def _fleet(cls, v: str) -> str:
        return check_fleet_name(v)

    @field_validator("parameters")
    @classmethod
    def _params(cls, v: dict[str, float]) -> dict[str, float]:
        missing = [p for p in PHYSICAL_PARAMETERS if p not in v]
        if missing:
            raise ValueError(f"parameters lack {missing}")
        return v


# ---------------------------------------------------------------- truth
class ShipTruth(_Message):
    """Simulator ground truth (evaluation only; the service never uses it)."""

    fleet: str
    ship_id: int
    step: int
    time: float
    eta: tuple[float, float, float] = Field(description="x [m], y [m], psi [rad]")
    nu: tuple[float, float, float] = Field(description="u [m/s], v [m/s], r [rad/s] (body)")
    eta_ref: tuple[float, float, float] = Field(description="Reference pose [m, m, rad]")


# ---------------------------------------------------------------- faults
class FaultCommand(_Message):
    """Change one local filter's model parameter by a relative amount from a time on.

    The real ship is unchanged: only the filter's model is wrong.
    """

    fleet: str = "default"
    filter_id: int = Field(ge=0)
    param: ParameterName
    change: float = Field(gt=-0.5, lt=0.5, description="Relative change, e.g. 0.005 = +0.5 %")
    at: float | None = Field(
        default=None, ge=0, description="Simulated time the fault starts [s]; None = now"
    )
    end: float | None = Field(default=None, ge=0, description="Time it is repaired [s]")

    @field_validator("fleet")
    @classmethod
    def _fleet(cls, v: str) -> str:
        return check_fleet_name(v)


class FaultAck(_Message):
    accepted: bool
    message: str
    command: FaultCommand | None = None
    start_step: int | None = Field(default=None, description="First step the fault acts on")
