"""Which ships a shard takes: a stable hash of the ship id, modulo the number of shards."""

from __future__ import annotations

import dataclasses
import functools
import re
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ..schema import EstimateArrays, ship_slice

__all__ = ["ShardSpec", "shard_of"]

#: the ship -> shard hash is the publishers' ship -> slice hash: shard K of N takes slice K of N
shard_of = ship_slice


@functools.lru_cache(maxsize=256)
def _mine(ids: bytes, index: int, count: int) -> npt.NDArray[np.bool_]:
    """:meth:`ShardSpec.mine` of the int64 ids ``ids`` (their bytes: the cache's key)."""
    out = shard_of(np.frombuffer(ids, np.int64), count) == index
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class ShardSpec:
    """Shard ``index`` of ``count`` (``--shard K/N``: K in 0 .. N-1)."""

    index: int
    count: int

    def __post_init__(self) -> None:
        if self.count < 1 or not 0 <= self.index < self.count:
            raise ValueError(f"shard {self.index}/{self.count}: K must be in 0 .. N-1, N >= 1")

    @classmethod
    def parse(cls, text: str) -> ShardSpec:
        """``"K/N"`` -> ShardSpec(K, N); ValueError naming the form otherwise."""
        m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
        if m is None:
            raise ValueError(f"--shard {text!r}: expected K/N, e.g. 0/2")
        return cls(int(m.group(1)), int(m.group(2)))

    def mine(self, ship_ids: npt.NDArray[np.int64]) -> npt.NDArray[np.bool_]:
        """Which of ``ship_ids`` this shard takes (read-only: a filter's batches bring the
        same ids step after step, and their answer is kept)."""
        return _mine(np.ascontiguousarray(ship_ids, np.int64).tobytes(), self.index, self.count)

    def takes_slice(self, index: int, count: int) -> bool:
        """Whether slice ``index`` of ``count`` holds ships of this shard: slice K of N, or
        any slice of a count N does not divide (whose ships are then masked)."""
        return count % self.count != 0 or index % self.count == self.index

    def slices_taken(self, count: int) -> int:
        """How many of a step's ``count`` slices of a filter hold this shard's ships (the
        slices :meth:`takes_slice` takes)."""
        return count // self.count if count % self.count == 0 else count

    def take(self, b: EstimateArrays) -> EstimateArrays:
        """The rows of batch ``b`` of this shard's ships (what a shard's decoder keeps)."""
        m = self.mine(b.ship_ids)
        rows = ("ship_ids", "track_age", "y_pred", "innovation", "innovation_cov", "u", "z")
        out = {name: getattr(b, name)[m] for name in rows}
        return dataclasses.replace(b, **out, measured=None if b.measured is None else b.measured[m])

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"
