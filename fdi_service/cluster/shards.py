"""Which ships a shard takes: a stable hash of the ship id, modulo the number of shards."""

from __future__ import annotations

import dataclasses
import functools
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from ..schema import EstimateArrays

__all__ = ["ShardSpec", "shard_of"]

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def shard_of(ship_ids: npt.NDArray[np.integer[Any]], n: int) -> npt.NDArray[np.int64]:
    """The shard (0 .. n-1) of each ship id: the splitmix64 finaliser of the id, modulo n.

    Stable across processes, hosts and versions (no Python ``hash`` salt), and even over
    ids that share their last digits (MMSI blocks of one flag state or operator).
    """
    x = np.asarray(ship_ids).astype(np.uint64)
    x = (x ^ (x >> np.uint64(30))) * _M1
    x = (x ^ (x >> np.uint64(27))) * _M2
    x ^= x >> np.uint64(31)
    return (x % np.uint64(n)).astype(np.int64)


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

    def take(self, b: EstimateArrays) -> EstimateArrays:
        """The rows of batch ``b`` of this shard's ships (what a shard's decoder keeps)."""
        m = self.mine(b.ship_ids)
        rows = ("ship_ids", "track_age", "y_pred", "innovation", "innovation_cov", "u", "z")
        out = {name: getattr(b, name)[m] for name in rows}
        return dataclasses.replace(b, **out, measured=None if b.measured is None else b.measured[m])

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"
