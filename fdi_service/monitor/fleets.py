"""All fleets of a service: a :class:`~fdi_service.monitor.fleet.FleetMonitor` each."""

from __future__ import annotations

from collections import defaultdict

from ..schema import Diagnosis, EstimateArrays, FilterDescriptor
from .alignment import Rejected
from .config import MonitorConfig
from .fleet import FleetMonitor

__all__ = ["Monitor"]


class Monitor:
    """All fleets. Fleets start when the descriptors of their filters are known."""

    def __init__(self, cfg: MonitorConfig | None = None) -> None:
        self.cfg = cfg or MonitorConfig()
        self.fleets: dict[str, FleetMonitor] = {}

    def add_descriptor(self, d: FilterDescriptor) -> None:
        if d.fleet in self.fleets:
            self.fleets[d.fleet].add_descriptor(d)
        else:
            self.fleets[d.fleet] = FleetMonitor(d.fleet, self.cfg, [d])

    def ingest(self, b: EstimateArrays) -> list[Diagnosis]:
        """Take one batch; return the diagnoses of the windows it closed.

        Raises
        ------
        Rejected
            With reason ``unknown_fleet``, ``unknown_filter``, ``late_step`` or ``duplicate``.
        """
        fm = self.fleets.get(b.fleet)
        if fm is None:
            raise Rejected("unknown_fleet", f"no descriptor of fleet {b.fleet!r} yet")
        return fm.ingest(b)

    def ingest_many(
        self, batches: list[EstimateArrays]
    ) -> tuple[list[Diagnosis], list[tuple[EstimateArrays, Rejected]]]:
        """Several batches (a replay), per fleet all accepted before any step is processed;
        returns the diagnoses and the rejected batches with their reasons."""
        out: list[Diagnosis] = []
        rejected: list[tuple[EstimateArrays, Rejected]] = []
        by_fleet: dict[str, list[EstimateArrays]] = defaultdict(list)
        for b in batches:
            if b.fleet in self.fleets:
                by_fleet[b.fleet].append(b)
            else:
                rejected.append((b, Rejected("unknown_fleet", f"no descriptor of {b.fleet!r}")))
        for fleet, bs in by_fleet.items():
            d, r = self.fleets[fleet].ingest_many(bs)
            out += d
            rejected += r
        return out, rejected
