"""Fault injection into local filters' models: a relative change of one parameter.

Only the filter's model changes; the real ship is untouched. A fault acts from its start
step on and, if it has an end, is repaired from that step on. Several faults may overlap;
they compose multiplicatively on the same filter.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from fdi_service.models.ship import ShipParameters
from fdi_service.schema import PHYSICAL_PARAMETERS


@dataclass(frozen=True)
class Fault:
    """``param`` of ``filter_id``'s model multiplied by (1 + change) over [start, end) steps."""

    filter_id: int
    param: str
    change: float
    start_step: int
    end_step: int | None = None

    def active(self, step: int) -> bool:
        return step >= self.start_step and (self.end_step is None or step < self.end_step)


class FaultSchedule:
    """The faults of a run; answers which model each filter uses at a step."""

    def __init__(self, nominal: ShipParameters, n_filters: int) -> None:
        self.nominal = nominal
        self.n_filters = n_filters
        self.faults: list[Fault] = []

    def add(self, fault: Fault) -> None:
        if not 0 <= fault.filter_id < self.n_filters:
            raise ValueError(f"filter {fault.filter_id} not in 0..{self.n_filters - 1}")
        if fault.param not in PHYSICAL_PARAMETERS:
            raise ValueError(f"unknown parameter {fault.param!r}")
        self.faults.append(fault)

    def parameters(self, filter_id: int, step: int) -> ShipParameters:
        p = self.nominal
        for f in self.faults:
            if f.filter_id == filter_id and f.active(step):
                p = p.changed(f.param, f.change)
        return p

    def changed_at(self, step: int) -> set[int]:
        """Filters whose model changes at ``step`` (a fault starts or ends)."""
        return {f.filter_id for f in self.faults if step in (f.start_step, f.end_step)}


_SPEC = re.compile(r"^\s*(\w+)\s*=\s*([^,]+?)\s*$")


def parse_fault_spec(spec: str) -> dict[str, str]:
    """'filter=2,param=d11,change=0.5%,at=1200[,end=3000]' -> dict of its fields."""
    out: dict[str, str] = {}
    for part in spec.split(","):
        m = _SPEC.match(part)
        if not m:
            raise ValueError(f"bad fault field {part!r} in {spec!r} (want key=value)")
        out[m.group(1)] = m.group(2)
    unknown = set(out) - {"filter", "param", "change", "at", "end"}
    if unknown or not {"filter", "param", "change"} <= set(out):
        raise ValueError(
            f"fault {spec!r}: need filter, param, change (optional at, end); got {sorted(out)}"
        )
    return out
