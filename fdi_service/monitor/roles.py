"""A fleet monitor's part in a sharded deployment (:mod:`fdi_service.cluster`).

- :class:`ShardRole`: the monitor takes its shard's ships only, never calibrates (it takes
  the aggregator's calibration, :meth:`ShardRole.adopt`), and instead of testing windows
  hands out its sums per block of ``block_steps`` steps (:meth:`ShardRole.roll`).
- :class:`AggregatorRole`: the monitor calibrates on every ship during the reference
  period, as one process does; afterwards it takes no batches, only the shards' partials,
  which its :class:`~fdi_service.cluster.joiner.BlockJoiner` joins into blocks, and
  watches how the publishers cut their batches (:class:`SliceWatch`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from ..cluster.shards import ShardSpec
from ..schema import Diagnosis, EstimateArrays, FilterStatus
from .alignment import Rejected
from .config import MonitorConfig
from .sums import WindowSums

if TYPE_CHECKING:  # the cluster's modules build on .sums: imported where used
    from ..cluster.joiner import BlockJoiner, Joined
    from ..cluster.partials import Partial
    from ..cluster.signed import CalibrationMessage
    from .fleet import FleetMonitor

__all__ = ["AggregatorRole", "ShardRole", "SliceWatch"]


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

    def check_slice(self, fleet: str, b: EstimateArrays) -> None:
        """Take a slice of this shard's ships only (Rejected ``other_slice``)."""
        if b.slice_count > 1 and not self.spec.takes_slice(b.slice_index, b.slice_count):
            raise Rejected(
                "other_slice",
                f"{fleet}/{b.filter_id}: slice {b.slice_index} of {b.slice_count} holds no "
                f"ship of shard {self.spec}",
            )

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


class SliceWatch:
    """An aggregator's watch on how its filters' batches are cut (schema version 4).

    Shard K of N subscribes to the whole batches and to slice K of N only, so batches cut
    in any other number of slices reach none of the shards, and no window comes out. The
    aggregator sees them while it takes batches (:mod:`fdi_service.runtime` keeps it
    subscribed while a filter's slicing is wrong), and says so until it is put right.
    """

    def __init__(self, n_shards: int) -> None:
        self.n_shards = n_shards
        #: the filters whose batches come in a slice count the shards do not take, and that
        #: count
        self.mismatch: dict[int, int] = {}

    def changes(self, filter_id: int, count: int) -> bool:
        """Whether a batch of ``filter_id`` in ``count`` slices (1: whole) changes what the
        watch says of the filter."""
        wrong = count not in (1, self.n_shards)
        return self.mismatch.get(filter_id) != (count if wrong else None)

    def note(self, filter_id: int, count: int) -> str | None:
        """Take a batch's slice count; the filter's :meth:`advice` when its slicing has
        just turned wrong (a notice's summary), else None."""
        if not self.changes(filter_id, count):
            return None
        if count in (1, self.n_shards):
            del self.mismatch[filter_id]
            return None
        self.mismatch[filter_id] = count
        return self.advice(filter_id, count)

    def advice(self, filter_id: int, count: int) -> str:
        """What is wrong with a filter's slicing, and what to do."""
        n = self.n_shards
        return (
            f"filter {filter_id}: its batches come in {count} slices, and the {n} shards "
            f"subscribe to slice K of {n}: they get none of them (publish with --slices {n}, "
            "or unsliced)"
        )

    def problems(self) -> list[str]:
        """The :meth:`advice` of every filter whose slicing is wrong (its health's lines)."""
        return [self.advice(l, count) for l, count in sorted(self.mismatch.items())]


@dataclass
class AggregatorRole:
    """The aggregator of ``n_shards`` shards, with blocks of ``block_steps`` steps."""

    n_shards: int
    block_steps: int = 10
    joiner: BlockJoiner | None = None
    #: shards whose liveliness token is up
    alive: set[int] = field(default_factory=set)
    slices: SliceWatch = field(init=False)

    def __post_init__(self) -> None:
        self.slices = SliceWatch(self.n_shards)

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
