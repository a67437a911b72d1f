"""Fault injection into the simulated fleet: a filter's model or tuning, or a sensor's reports.

Filter faults change only what the local filter assumes; the real ship is untouched:

- ``param`` -- a relative change of one physical parameter of the filter's model (m11 ... d33);
- ``q_scale``, ``r_scale`` -- the filter runs k Q or k R (a mistuned filter).

Sensor faults change what one cell's sensor reports, seen by every filter that uses it (in
the simulator each cell's filter has its own sensor; with ``shared_sensors`` one feed,
sensor 0, serves them all): ``bias_x``, ``bias_y`` [m] and ``bias_psi`` [rad] add to the
reports, ``latency`` [s] reports the pose of that long ago.

A fault acts from its start step on and, if it has an end, is repaired from that step on.
Several faults may overlap; they compose (relative changes and factors multiply, biases add)
on the same filter or sensor.
"""

from __future__ import annotations

from dataclasses import dataclass

from fdi_service.models.ship import ShipParameters
from fdi_service.schema import (
    PHYSICAL_PARAMETERS,
    SENSOR_FAULT_KINDS,
    FaultCommand,
    parse_fault_spec,
)

__all__ = [
    "Fault",
    "FaultSchedule",
    "SensorFault",
    "fault_command",
    "parse_fault_spec",
]

#: the filter-fault kinds that scale the filter's noise covariances
NOISE_KINDS = ("q_scale", "r_scale")


@dataclass(frozen=True)
class Fault:
    """A fault of filter ``filter_id`` over [start, end) steps: ``param`` of its model times
    (1 + change) (kind ``param``), or its Q or R times ``change`` (``param`` = the kind,
    ``q_scale`` or ``r_scale``)."""

    filter_id: int
    param: str
    change: float
    start_step: int
    end_step: int | None = None

    def active(self, step: int) -> bool:
        return step >= self.start_step and (self.end_step is None or step < self.end_step)


@dataclass(frozen=True)
class SensorFault:
    """A fault of sensor ``sensor_id`` over [start, end) steps: ``kind`` (bias_x, bias_y [m],
    bias_psi [rad], latency [s]) of size ``change``."""

    sensor_id: int
    kind: str
    change: float
    start_step: int
    end_step: int | None = None

    def active(self, step: int) -> bool:
        return step >= self.start_step and (self.end_step is None or step < self.end_step)


class FaultSchedule:
    """The faults of a run; answers which model and noise each filter uses at a step and
    what each sensor does."""

    def __init__(self, nominal: ShipParameters, n_filters: int) -> None:
        self.nominal = nominal
        self.n_filters = n_filters
        self.faults: list[Fault] = []
        self.sensor_faults: list[SensorFault] = []

    def add(self, fault: Fault) -> None:
        if not 0 <= fault.filter_id < self.n_filters:
            raise ValueError(f"filter {fault.filter_id} not in 0..{self.n_filters - 1}")
        if fault.param in NOISE_KINDS:
            if not fault.change > 0:
                raise ValueError(f"{fault.param} is a factor > 0, not {fault.change}")
        elif fault.param not in PHYSICAL_PARAMETERS:
            raise ValueError(f"unknown parameter {fault.param!r}")
        self.faults.append(fault)

    def add_sensor(self, fault: SensorFault, n_sensors: int) -> None:
        if not 0 <= fault.sensor_id < n_sensors:
            raise ValueError(
                f"sensor {fault.sensor_id} not in 0..{n_sensors - 1}"
                + (" (one shared feed: sensor 0)" if n_sensors == 1 else "")
            )
        if fault.kind not in SENSOR_FAULT_KINDS:
            raise ValueError(f"unknown sensor fault {fault.kind!r}")
        self.sensor_faults.append(fault)

    def parameters(self, filter_id: int, step: int) -> ShipParameters:
        p = self.nominal
        for f in self.faults:
            if f.filter_id == filter_id and f.active(step) and f.param not in NOISE_KINDS:
                p = p.changed(f.param, f.change)
        return p

    def noise(self, filter_id: int, step: int) -> tuple[float, float]:
        """The factors (Q, R) filter ``filter_id`` runs with at ``step``."""
        q = r = 1.0
        for f in self.faults:
            if f.filter_id == filter_id and f.active(step):
                if f.param == "q_scale":
                    q *= f.change
                elif f.param == "r_scale":
                    r *= f.change
        return q, r

    def changed_at(self, step: int) -> set[int]:
        """Filters whose model or noise changes at ``step`` (a fault starts or ends)."""
        return {f.filter_id for f in self.faults if step in (f.start_step, f.end_step)}

    def sensors_at(self, step: int) -> list[SensorFault]:
        """The sensor faults active at ``step``."""
        return [f for f in self.sensor_faults if f.active(step)]


def fault_command(spec: str, fleet: str) -> FaultCommand:
    """A fault command from its spec (``fleet-sim run --fault``; :meth:`FaultCommand.from_spec`)."""
    return FaultCommand.from_spec(spec, fleet)
