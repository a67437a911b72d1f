"""All fleets of a service: a :class:`~fdi_service.monitor.fleet.FleetMonitor` each."""

from __future__ import annotations

from collections import defaultdict

from ..cluster.shards import ShardSpec
from ..schema import Diagnosis, EstimateArrays, FilterDescriptor
from .alignment import Rejected
from .config import MonitorConfig
from .fleet import FleetMonitor
from .roles import AggregatorRole, ShardRole

__all__ = ["Monitor"]


class Monitor:
    """All fleets. Fleets start when the descriptors of their filters are known.

    Parameters
    ----------
    cfg : MonitorConfig, optional
    shard : ShardSpec, optional
        This process is that shard (:class:`~fdi_service.monitor.roles.ShardRole`).
    aggregate : int, optional
        This process aggregates that many shards (:class:`~.roles.AggregatorRole`).
    block_steps : int
        Steps per block of partial sums (an aggregator's; shards take the aggregator's).
    source : str
        This process's name in the partials it gives.
    """

    def __init__(
        self,
        cfg: MonitorConfig | None = None,
        *,
        shard: ShardSpec | None = None,
        aggregate: int | None = None,
        block_steps: int = 10,
        source: str = "",
    ) -> None:
        if shard is not None and aggregate is not None:
            raise ValueError("a process is a shard or an aggregator, not both")
        self.cfg = cfg or MonitorConfig()
        self.fleets: dict[str, FleetMonitor] = {}
        self.shard, self.aggregate = shard, aggregate
        self.block_steps, self.source = block_steps, source

    def add_descriptor(self, d: FilterDescriptor) -> None:
        if d.fleet in self.fleets:
            self.fleets[d.fleet].add_descriptor(d)
            return
        fm = self.fleets[d.fleet] = FleetMonitor(d.fleet, self.cfg, [d])
        if self.shard is not None:
            fm.shard = ShardRole(self.shard, self.source, self.block_steps)
            fm.aligner.slices_taken = self.shard.slices_taken
        if self.aggregate is not None:
            fm.aggregator = AggregatorRole(self.aggregate, self.block_steps)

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
