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
from ..schema import Diagnosis, FilterStatus
from .alignment import Rejected
from .config import MonitorConfig
from .sums import WindowSums

if TYPE_CHECKING:  # the cluster's modules build on .sums: imported where used
    from ..cluster.joiner import BlockJoiner, Joined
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

    def take(self, fm: FleetMonitor, p: Partial) -> list[Diagnosis]:
        """Shard p.shard's sums of a block; the diagnoses of the windows the blocks it
        completes close (Rejected: ``not_calibrated``, ``bad_partial``)."""
        if fm.phase != "monitoring":
            raise Rejected("not_calibrated", f"{fm.fleet}: a partial before the calibration")
        joiner = self.joiner or self.begin(p.block)  # a restored calibration: from now
        try:
            joined = joiner.offer(p)
        except ValueError as exc:
            raise Rejected("bad_partial", str(exc)) from None
        return self._windows(fm, joined)

    def set_alive(self, fm: FleetMonitor, alive: set[int]) -> list[Diagnosis]:
        """The shards whose token is up; the diagnoses of the windows their going closes."""
        self.alive = set(alive)
        if self.joiner is None or fm.phase != "monitoring":
            return []
        return self._windows(fm, self.joiner.set_alive(alive))

    def _windows(self, fm: FleetMonitor, joined: list[Joined]) -> list[Diagnosis]:
        """Add joined blocks to the fleet's window ring; the windows they close, tested, or
        reported incomplete where a shard's sums are missing."""
        out = []
        for j in joined:
            ring = fm.windows
            ring.open = WindowSums.merged([ring.open, j.sums], 0)
            merged = ring.close_if_full()
            if merged is not None:
                out.append(self._incomplete(fm, merged) if merged.missing else fm.tested(merged))
        return out

    def _incomplete(self, fm: FleetMonitor, win: WindowSums) -> Diagnosis:
        """The report of a window some shard's sums are missing from: nothing is tested, the
        filters are unmonitored for it (never reported healthy on part of the ships)."""
        missing = sorted(win.missing)
        status: dict[int, FilterStatus] = dict.fromkeys(range(fm.n_filters), "unmonitored")
        return fm.report(
            win,
            status,
            alarm=False,
            global_=None,
            isolated=[],
            raised_by=[],
            bank=[],
            sensitivity=[],
            minmax=[],
            summary=f"window {win.index} incomplete: the sums of shard(s) {missing} of "
            f"{self.n_shards} are missing (down, restarted or behind); not tested",
            incomplete_shards=missing,
        )
