"""The aggregator's side of the blocks: the shards' partials of each block, joined in block
order once every shard has given its own, or marked incomplete once a missing shard is gone.

A shard is *gone* for block b when its liveliness token is gone, when it has already given
a later block (it never will give b: it skipped it, or it restarted after it), or when
``max_pending`` later blocks wait behind b. An incomplete block still adds the sums of the
shards that gave it (so that windows keep their length in samples), with the missing shards
named: a window with such a block is not tested (:class:`~fdi_service.monitor.sums.WindowSums`
``missing``). Before the first block every shard gave after a calibration (the shards take it
one by one), blocks given up are dropped, not joined: the windows start with the shards.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ..monitor.sums import WindowSums
from .partials import Partial

__all__ = ["BlockJoiner", "Joined"]

#: blocks kept waiting for a slow shard before the oldest is given up [blocks]
MAX_PENDING = 64


@dataclass(frozen=True)
class Joined:
    """Block ``block``'s sums over the shards that gave it; ``missing``: those that did not."""

    block: int
    sums: WindowSums
    missing: frozenset[int]


@dataclass
class BlockJoiner:
    """Partials of ``n_shards`` shards, joined per block (module docstring).

    Parameters
    ----------
    n_shards : int
        N, the shards every block needs.
    start_block : int
        The first block of the calibration (earlier ones are dropped) [blocks].
    """

    n_shards: int
    start_block: int = 0
    max_pending: int = MAX_PENDING
    #: shards whose liveliness token is up (the transport keeps it)
    alive: set[int] = field(default_factory=set)
    pending: dict[int, dict[int, WindowSums]] = field(default_factory=dict)
    #: per shard, the last block it gave
    last: dict[int, int] = field(default_factory=dict)
    done: int = -1  # the last block joined or given up
    late: int = 0  # partials of blocks already joined (or before the calibration)
    incomplete: int = 0  # blocks joined without every shard
    #: whether some block had every shard (before it, blocks given up are dropped)
    started: bool = False
    skipped: int = 0  # blocks given up before the start

    def offer(self, p: Partial) -> list[Joined]:
        """Take shard p.shard's sums of block p.block; the blocks now joined, in order."""
        if p.n_shards != self.n_shards:
            raise ValueError(
                f"a partial of shard {p.shard}/{p.n_shards}; this aggregator joins "
                f"{self.n_shards} shards (--shards)"
            )
        if p.block <= self.done or p.block < self.start_block:
            self.late += 1
            return []
        self.pending.setdefault(p.block, {}).setdefault(p.shard, p.sums)
        self.last[p.shard] = max(self.last.get(p.shard, -1), p.block)
        return self.ready()

    def set_alive(self, shards: set[int]) -> list[Joined]:
        """The shards alive now; the blocks their going completes (given up), in order."""
        self.alive = set(shards)
        return self.ready()

    def ready(self) -> list[Joined]:
        """Join the oldest blocks while each is complete or its missing shards are gone."""
        out: list[Joined] = []
        while self.pending:
            b = min(self.pending)
            given = self.pending[b]
            missing = frozenset(range(self.n_shards)) - given.keys()
            crowded = len(self.pending) > self.max_pending
            if missing and not crowded and not all(self._gone(j, b) for j in missing):
                break
            del self.pending[b]
            self.done = b
            if missing and not self.started:
                self.skipped += 1
                continue
            self.started = True
            if missing:
                self.incomplete += 1
            out.append(Joined(b, WindowSums.joined(given, self.n_shards, missing), missing))
        return out

    def _gone(self, shard: int, block: int) -> bool:
        return shard not in self.alive or self.last.get(shard, -1) > block
