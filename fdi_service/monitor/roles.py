"""A fleet monitor's part in a sharded deployment (:mod:`fdi_service.cluster`).

- :class:`ShardRole`: the monitor takes its shard's ships only, never calibrates (it takes
  the aggregator's calibration, :meth:`ShardRole.adopt`), and instead of testing windows
  hands out its sums per block of ``block_steps`` steps (:meth:`ShardRole.roll`).
- :class:`AggregatorRole`: the monitor calibrates on every ship during the reference
  period, as one process does; afterwards it takes no batches, only the shards' partials,
  which its :class:`~fdi_service.cluster.joiner.BlockJoiner` joins into blocks.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from ..cluster.shards import ShardSpec
from .config import MonitorConfig
from .sums import WindowSums

if TYPE_CHECKING:  # the cluster's modules build on .sums: imported where used
    from ..cluster.joiner import BlockJoiner
    from ..cluster.partials import Partial
    from ..cluster.signed import CalibrationMessage
    from .fleet import FleetMonitor

__all__ = ["AggregatorRole", "ShardRole"]


@dataclass
class ShardRole:
    """Shard ``spec`` of a deployment; ``source`` names this process in its partials."""

    spec: ShardSpec
    source: str = ""
    block_steps: int = 10
    #: the first block to give (from the calibration); None: not calibrated yet
    first_block: int | None = None
    #: the block being filled (the monitor's open window sums)
    block: int | None = None
    out: list[Partial] = field(default_factory=list)

    def roll(self, fm: FleetMonitor, k: int) -> bool:
        """Step k is about to be added: hand out the block it closes; whether step k is
        one this shard sums (calibrated, at or after the first block)."""
        if fm.phase != "monitoring" or self.first_block is None:
            return False
        b = k // self.block_steps
        if b < self.first_block:
            return False
        if self.block is None:
            fm.windows.open = WindowSums()
        elif b != self.block:
            from ..cluster.partials import Partial

            self.out.append(
                Partial(
                    fm.fleet, self.spec.index, self.spec.count, self.block, fm.windows.open,
                    self.source,
                )
            )  # fmt: skip
            fm.windows.open = WindowSums()
        self.block = b
        return True

    def take(self) -> list[Partial]:
        """The blocks handed out since the last call."""
        out, self.out = self.out, []
        return out

    def adopt(self, fm: FleetMonitor, m: CalibrationMessage) -> bool:
        """Monitor as the aggregator calibrated: its options and state; whether it took."""
        fm.reconfigure(MonitorConfig.from_dict(m.config))
        if not fm.restore_state(m.state, summary="calibration taken from the aggregator"):
            return False
        self.first_block, self.block_steps, self.block = m.first_block, m.block_steps, None
        return True


@dataclass
class AggregatorRole:
    """The aggregator of ``n_shards`` shards, with blocks of ``block_steps`` steps."""

    n_shards: int
    block_steps: int = 10
    joiner: BlockJoiner | None = None
    #: shards whose liveliness token is up
    alive: set[int] = field(default_factory=set)

    def begin(self, first_block: int) -> BlockJoiner:
        """Join blocks from ``first_block`` on (a new calibration's)."""
        from ..cluster.joiner import BlockJoiner

        self.joiner = BlockJoiner(self.n_shards, first_block, alive=set(self.alive))
        return self.joiner
