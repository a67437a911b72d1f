"""Filter descriptors, ship truth and fault commands (JSON messages)."""

from __future__ import annotations

import math
import re
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from .base import (
    KIND_SPECS,
    OUTPUT_NAMES,
    ParameterName,
    _Message,
    check_fleet_name,
    parse_change,
)

__all__ = [
    "Geodetic",
    "Grid",
    "LinearSpec",
    "ModelKindName",
    "FilterDescriptor",
    "ShipTruth",
    "FAULT_KINDS",
    "SENSOR_FAULT_KINDS",
    "FaultKind",
    "FaultCommand",
    "FaultAck",
    "parse_fault_spec",
]


# ---------------------------------------------------------------- descriptors
ModelKindName = Literal["ship3dof", "usv", "cv", "ct", "linear"]


class Geodetic(BaseModel):
    """Where the grid's plane coordinates lie on the chart (schema version 2).

    Plane x [m] points east and y [m] north of the projection's origin; ``projection`` names
    the map projection centred there: ``aeqd`` azimuthal equidistant (distances from the
    origin exact; the replay's default) or ``tmerc`` transverse Mercator. On the WGS 84
    ellipsoid; :mod:`fdi_service.geo` converts (pyproj).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    origin_lat: float = Field(ge=-90, le=90, description="Latitude of the origin [deg]")
    origin_lon: float = Field(ge=-180, le=180, description="Longitude of the origin [deg]")
    projection: Literal["aeqd", "tmerc"] = "aeqd"


class Grid(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    rows: int = Field(ge=1, le=64)
    cols: int = Field(ge=1, le=64)
    cell_size: float = Field(gt=0, allow_inf_nan=False, description="Side of a square cell [m]")
    origin: tuple[float, float] = Field(description="South-west corner of the area [m]")
    geodetic: Geodetic | None = Field(
        None, description="The chart the plane coordinates lie on (None: a local plane)"
    )


def _matrix(name: str, m: list[list[float]], shape: tuple[int, int] | None = None) -> np.ndarray:
    a = np.asarray(m, dtype=float)
    if a.ndim != 2 or 0 in a.shape:
        raise ValueError(f"{name} must be a non-empty matrix, got shape {a.shape}")
    if shape is not None and a.shape != shape:
        raise ValueError(f"{name} must be {shape[0]}x{shape[1]}, got {a.shape[0]}x{a.shape[1]}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} has NaN or inf entries")
    return a


def _covariance(name: str, m: list[list[float]], n: int) -> None:
    """Q or R: n x n, finite, symmetric positive semi-definite."""
    a = _matrix(name, m, (n, n))
    scale = max(float(np.abs(a).max()), 1e-300)
    if not np.allclose(a, a.T, rtol=1e-9, atol=1e-12 * scale):
        raise ValueError(f"{name} is not symmetric")
    if float(np.linalg.eigvalsh(0.5 * (a + a.T)).min()) < -1e-9 * scale:
        raise ValueError(f"{name} is not positive semi-definite")


class LinearSpec(BaseModel):
    """The model of a ``linear`` filter: x(k+1) = F x(k) + B u(k) + w, z = H x + v, one
    cycle ``ts`` apart; Cov(w) = Q and Cov(v) = R are the descriptor's noise matrices."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    f: list[list[float]] = Field(description="State transition F (n x n) [-]")
    h: list[list[float]] = Field(description="Measurement matrix H (outputs x n) [-]")
    b: list[list[float]] | None = Field(None, description="Input matrix B (n x inputs)")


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
    model_kind: ModelKindName = Field(
        "ship3dof",
        description="ship3dof: the 3-DOF ship of Eqs. 10.12-10.17 (input: earth-frame force "
        "[N, N, N m]); usv: the underactuated vessel of Eq. 10.119 (input [tau_u, 0, tau_r] "
        "[m/s^2, -, rad/s^2]; parameters M = I, D = diag(0, beta, 0)); cv: nearly constant "
        "velocity in the plane (parameter accel_psd, the white-acceleration intensity "
        "[m^2/s^3]; state x, y, vx, vy); ct: coordinated turn (accel_psd and turn_psd "
        "[rad^2/s^3]; state x, y, speed, course, turn rate); linear: any linear-Gaussian "
        "filter, its F, H and B in `linear`",
    )
    filter_kind: str = "sdkf-ekf"
    parameters: dict[str, float] = Field(
        default_factory=dict, description="The model kind's parameters (SI units)"
    )
    outputs: tuple[str, ...] | None = Field(
        None,
        description="Measured channels, in the order of the batches' columns: x, y [m] and "
        "at most one angle, psi (heading) or course (over ground) [rad] (default: the kind's)",
    )
    inputs: tuple[str, ...] | None = Field(
        None, description="Names of the input channels, possibly none (default: the kind's)"
    )
    linear: LinearSpec | None = Field(None, description="F, H, B of a `linear` filter")
    ts: float = Field(gt=0, allow_inf_nan=False, description="Cycle (sampling period) Ts [s]")
    process_noise: list[list[float]] = Field(description="Q, in the kind's state (SI units)")
    measurement_noise: list[list[float]] = Field(description="R, outputs x outputs [m^2, rad^2]")

    @field_validator("fleet")
    @classmethod
    def _fleet(cls, v: str) -> str:
        return check_fleet_name(v)

    @field_validator("parameters")
    @classmethod
    def _finite(cls, v: dict[str, float]) -> dict[str, float]:
        bad = [k for k, x in v.items() if not math.isfinite(x)]
        if bad:
            raise ValueError(f"parameters {bad} are not finite")
        return v

    @field_validator("outputs")
    @classmethod
    def _outputs(cls, v: tuple[str, ...] | None) -> tuple[str, ...] | None:
        if v is None:
            return v
        unknown = [c for c in v if c not in OUTPUT_NAMES]
        if unknown:
            raise ValueError(f"unknown outputs {unknown}; choose from {list(OUTPUT_NAMES)}")
        if len(set(v)) != len(v) or v[:2] != ("x", "y") or len(v) > 3:
            raise ValueError(
                f"outputs {list(v)} must be x, y and at most one of psi, course, in that order"
            )
        return v

    @field_validator("inputs")
    @classmethod
    def _inputs(cls, v: tuple[str, ...] | None) -> tuple[str, ...] | None:
        if v is not None and (len(v) > 3 or len(set(v)) != len(v)):
            raise ValueError(f"inputs {list(v)}: at most three distinct names")
        return v

    @model_validator(mode="after")
    def _kind(self) -> FilterDescriptor:
        spec = KIND_SPECS[self.model_kind]
        missing = [p for p in spec.parameters if p not in self.parameters]
        if missing:
            raise ValueError(f"parameters of a {self.model_kind} filter lack {missing}")
        n_out, n_in, n_x = len(self.output_channels), len(self.input_channels), spec.state_dim
        if self.model_kind == "linear":
            if self.linear is None:
                raise ValueError("a linear filter's descriptor needs `linear` (F, H, B)")
            f = _matrix("linear.f", self.linear.f)
            n_x = f.shape[0]
            _matrix("linear.f", self.linear.f, (n_x, n_x))
            _matrix("linear.h", self.linear.h, (n_out, n_x))
            if self.linear.b is not None or n_in:
                if self.linear.b is None:
                    raise ValueError(f"{n_in} inputs declared but no linear.b")
                _matrix("linear.b", self.linear.b, (n_x, n_in))
        elif self.linear is not None:
            raise ValueError(f"`linear` is for model_kind linear, not {self.model_kind}")
        assert n_x is not None
        _covariance("process_noise", self.process_noise, n_x)
        _covariance("measurement_noise", self.measurement_noise, n_out)
        return self

    @property
    def output_channels(self) -> tuple[str, ...]:
        """The declared outputs, or the kind's."""
        return self.outputs if self.outputs is not None else KIND_SPECS[self.model_kind].outputs

    @property
    def input_channels(self) -> tuple[str, ...]:
        """The declared inputs, or the kind's."""
        return self.inputs if self.inputs is not None else KIND_SPECS[self.model_kind].inputs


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
#: what a fault command changes (FaultCommand.kind) and the unit of its ``change``: a model
#: parameter by a relative change; a filter's Q or R by a factor; a sensor's position bias
#: east or north [m], heading bias [rad], latency [s] or share of lost reports [-]
FAULT_KINDS: dict[str, str] = {
    "param": "relative",
    "q_scale": "factor",
    "r_scale": "factor",
    "bias_x": "m",
    "bias_y": "m",
    "bias_psi": "rad",
    "latency": "s",
    "dropout": "share",
}
#: the kinds that act on a sensor (``sensor_id``), not on a filter
SENSOR_FAULT_KINDS = ("bias_x", "bias_y", "bias_psi", "latency", "dropout")
FaultKind = Literal[
    "param", "q_scale", "r_scale", "bias_x", "bias_y", "bias_psi", "latency", "dropout"
]


class FaultCommand(_Message):
    """A fault from a time on: one local filter's model parameter by a relative amount
    (``kind`` "param", the default, with ``param``), its Q or R by a factor (``q_scale``,
    ``r_scale``), or one sensor's bias, latency or dropout (``sensor_id``; the unit of
    ``change`` is :data:`FAULT_KINDS`'s).

    The real ship is unchanged: only the filter's model, or what its sensor reports, is wrong.
    """

    fleet: str = "default"
    kind: FaultKind = Field(default="param", description="What the fault changes (FAULT_KINDS)")
    filter_id: int | None = Field(default=None, ge=0, description="The filter (filter kinds)")
    sensor_id: int | None = Field(
        default=None, ge=0, description="The sensor (sensor kinds): a cell's, or 0 = a shared feed"
    )
    param: ParameterName | None = Field(default=None, description="The parameter (kind param)")
    change: float = Field(
        description="param: relative change in (-0.5, 0.5), e.g. 0.005 = +0.5 %; q_scale, "
        "r_scale: factor > 0; bias_x, bias_y [m]; bias_psi [rad]; latency [s] >= 0; dropout: "
        "share of reports lost, 0-1"
    )
    at: float | None = Field(
        default=None, ge=0, description="Simulated time the fault starts [s]; None = now"
    )
    end: float | None = Field(default=None, ge=0, description="Time it is repaired [s]")

    @field_validator("fleet")
    @classmethod
    def _fleet(cls, v: str) -> str:
        return check_fleet_name(v)

    @field_validator("change", "at", "end")
    @classmethod
    def _finite(cls, v: float | None) -> float | None:
        if v is not None and not math.isfinite(v):
            raise ValueError("must be finite")
        return v

    @model_validator(mode="after")
    def _kind_fields(self) -> FaultCommand:
        sensor = self.kind in SENSOR_FAULT_KINDS
        if sensor and (self.sensor_id is None or self.filter_id is not None):
            raise ValueError(f"a {self.kind} fault names sensor_id, not filter_id")
        if not sensor and (self.filter_id is None or self.sensor_id is not None):
            raise ValueError(f"a {self.kind} fault names filter_id, not sensor_id")
        if (self.kind == "param") != (self.param is not None):
            raise ValueError("param is given with kind param, and only then")
        c = self.change
        if self.kind == "param" and not -0.5 < c < 0.5:
            raise ValueError(f"change {c} of a parameter must be a relative change in (-0.5, 0.5)")
        if self.kind in ("q_scale", "r_scale") and not 0.0 < c <= 1e4:
            raise ValueError(f"change {c} of {self.kind} must be a factor in (0, 1e4]")
        if self.kind == "latency" and c < 0:
            raise ValueError(f"a latency must be >= 0 s, got {c}")
        if self.kind == "dropout" and not 0.0 <= c <= 1.0:
            raise ValueError(f"a dropout is a share of reports, 0-1, got {c}")
        return self

    @classmethod
    def from_spec(cls, spec: str, fleet: str) -> FaultCommand:
        """The command of a spec such as ``filter=2,kind=q_scale,change=10,at=600`` or
        ``sensor=3,kind=bias_x,change=5`` (:func:`parse_fault_spec`); ValueError with one
        line naming the field and what is allowed."""
        return _fault_from_spec(spec, fleet)

    @property
    def target(self) -> str:
        """ "filter 2" or "sensor 3"."""
        return f"sensor {self.sensor_id}" if self.filter_id is None else f"filter {self.filter_id}"

    @property
    def what(self) -> str:
        """What changes and by how much, in the kind's unit: "d11 +1 %", "q_scale x10",
        "bias_x 5 m"."""
        unit = FAULT_KINDS[self.kind]
        if self.kind == "param":
            return f"{self.param} {self.change * 100:+.3g} %"
        if unit == "factor":
            return f"{self.kind} x{self.change:g}"
        if unit == "share":
            return f"{self.kind} {self.change:g} of reports"
        return f"{self.kind} {self.change:g} {unit}"


_SPEC = re.compile(r"^\s*(\w+)\s*=\s*([^,]+?)\s*$")
_KEYS = {"filter", "sensor", "param", "kind", "change", "at", "end"}


def parse_fault_spec(spec: str) -> dict[str, str]:
    """'filter=2,param=d11,change=0.5%,at=1200[,end=3000]' (or ``kind=`` in place of
    ``param=``, ``sensor=C`` in place of ``filter=L``) -> dict of its fields."""
    out: dict[str, str] = {}
    for part in spec.split(","):
        m = _SPEC.match(part)
        if not m:
            raise ValueError(f"bad fault field {part!r} in {spec!r} (want key=value)")
        out[m.group(1)] = m.group(2)
    unknown = set(out) - _KEYS
    targets = [k for k in ("filter", "sensor") if k in out]
    whats = [k for k in ("param", "kind") if k in out]
    if unknown or len(targets) != 1 or len(whats) != 1 or "change" not in out:
        raise ValueError(
            f"fault {spec!r}: need filter=L or sensor=C, param= or kind=, change= "
            f"(optional at, end); got {sorted(out)}"
        )
    return out


def _number(spec: str, key: str, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"fault {spec!r}: {key} {text!r} is not a number") from None
    if not math.isfinite(v):
        raise ValueError(f"fault {spec!r}: {key} must be finite, got {text!r}")
    return v


def _fault_from_spec(spec: str, fleet: str) -> FaultCommand:
    """A fault command from its spec (``fleet-sim run --fault``, ``fdi demo --fault``):

    - ``filter=2,param=d11,change=0.5%`` -- a model parameter by a relative change;
    - ``filter=2,kind=q_scale,change=10`` (``x10`` alike) -- the filter's Q or R times k;
    - ``sensor=3,kind=bias_x,change=5`` -- sensor 3's reports 5 m east (``bias_y`` north,
      ``bias_psi`` [rad], ``latency`` [s]);

    each with optional ``at`` and ``end`` [s]. Raises ValueError with one line naming the
    field and what is allowed.
    """
    f = parse_fault_spec(spec)
    kind = f.get("kind", "param")
    c = f["change"]
    if kind == "param":
        try:
            change = parse_change(c)
        except ValueError as exc:
            raise ValueError(f"fault {spec!r}: change {c!r}: {exc}") from None
    else:
        change = _number(spec, "change", c[1:] if c[:1] in ("x", "X") else c)
    target = "sensor" if "sensor" in f else "filter"
    fields = {
        "fleet": fleet,
        "kind": kind,
        f"{target}_id": int(_number(spec, target, f[target])),
        "param": f.get("param"),
        "change": change,
        "at": _number(spec, "at", f["at"]) if "at" in f else None,
        "end": _number(spec, "end", f["end"]) if "end" in f else None,
    }
    try:
        return FaultCommand.model_validate(fields)
    except ValueError as exc:  # pydantic's ValidationError: one line per field
        errors = getattr(exc, "errors", None)
        if errors is None:
            raise
        text = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'fault'}: {e['msg']}" for e in errors())
        raise ValueError(f"fault {spec!r}: {text}") from None


class FaultAck(_Message):
    accepted: bool
    message: str
    command: FaultCommand | None = None
    start_step: int | None = Field(default=None, description="First step the fault acts on")
