"""Running sums of the primary residuals: one block of samples, merged into windows.

Every sum adds (:meth:`WindowSums.merged`), so blocks make sliding windows, and disjoint
ship sets (shards) make one window. :class:`WindowRing` is the block being filled and the
ring of full blocks that make up a window.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from ..core.consistency import ConsistencySums

__all__ = ["TrackCounts", "WindowRing", "WindowSums", "add_to"]

Array = npt.NDArray[np.float64]


def add_to(sums: dict[int, Any], key: int, value: Any) -> None:
    """``sums[key] += value``, or ``value`` where the key has none yet (every running sum of a
    block or window is kept so, per filter)."""
    sums[key] = sums[key] + value if key in sums else value


@dataclass(frozen=True)
class TrackCounts:
    """Samples per ship slot of one filter in a block or window; blocks add.

    A window's ``sq`` = sum_t n_t^2 / N is what its variance needs where the tracks' own
    means differ (:func:`fdi_service.core.lsa.between_tracks`); a sum of squares does not
    add over blocks, the counts do.
    """

    counts: npt.NDArray[np.int64]
    #: per slot, the sums of (some components of) the samples' primary residuals, or None
    sums: Array | None = None

    @classmethod
    def of(cls, slots: npt.NDArray[np.integer[Any]], h: Array | None = None) -> TrackCounts:
        """The counts of the samples of ``slots`` (n,), and the sums of their rows h (n, p)."""
        counts = np.bincount(slots).astype(np.int64)
        if h is None:
            return cls(counts)
        sums = np.zeros((counts.size, h.shape[1]))
        np.add.at(sums, slots, h)
        return cls(counts, sums)

    @classmethod
    def interleaved(cls, parts: dict[int, TrackCounts], n_shards: int) -> TrackCounts:
        """The counts of disjoint ship sets (shards): shard j's slot i becomes slot
        i n_shards + j, so that a ship keeps its slot from block to block while every
        shard's ships come and go (a shard's slot i is not another's)."""
        size = n_shards * max((p.counts.size for p in parts.values()), default=0)
        counts = np.zeros(size, np.int64)
        with_sums = all(p.sums is not None for p in parts.values())
        width = next((p.sums.shape[1] for p in parts.values() if p.sums is not None), 0)
        sums = np.zeros((size, width)) if with_sums else None
        for j, p in parts.items():
            counts[j : j + n_shards * p.counts.size : n_shards] = p.counts
            if sums is not None and p.sums is not None:
                sums[j : j + n_shards * p.counts.size : n_shards] = p.sums
        return cls(counts, sums)

    def __add__(self, other: TrackCounts) -> TrackCounts:
        a, b = (self, other) if self.counts.size >= other.counts.size else (other, self)
        counts = a.counts.copy()
        counts[: b.counts.size] += b.counts
        sums = None
        if a.sums is not None and b.sums is not None:
            sums = a.sums.copy()
            sums[: b.counts.size] += b.sums
        return TrackCounts(counts, sums)

    @property
    def sq(self) -> float:
        """sum_t n_t^2 / N [samples] (0 without samples)."""
        n = int(self.counts.sum())
        c = self.counts.astype(float)
        return float(c @ c) / n if n else 0.0


def _total(arrays: list[Array | None]) -> Array | None:
    present = [a for a in arrays if a is not None]
    return np.sum(present, axis=0) if present else None


@dataclass
class WindowSums:
    """Running sums of one block of samples (or of a window: merged blocks); all add."""

    index: int = 0
    fused_sum: Array | None = None
    fused_gram: Array | None = None
    fused_outer: Array | None = None  # sum_k H_k H_k^T (core.lsa.window_own_covariance)
    fused_n: int = 0
    bank_sum: dict[int, Array] = field(default_factory=dict)
    bank_gram: dict[int, Array] = field(default_factory=dict)
    bank_n: dict[int, int] = field(default_factory=dict)
    bank_tracks: dict[int, TrackCounts] = field(default_factory=dict)
    consistency: dict[int, ConsistencySums] = field(default_factory=dict)
    phys_sum: dict[int, Array] = field(default_factory=dict)
    phys_gram: dict[int, Array] = field(default_factory=dict)
    phys_n: dict[int, int] = field(default_factory=dict)
    tuning_sum: dict[int, Array] = field(default_factory=dict)
    tuning_n: dict[int, int] = field(default_factory=dict)
    tuning_tracks: dict[int, TrackCounts] = field(default_factory=dict)
    #: per filter, its noise twins' summed scores (H, 3) and their sample count
    tuning_twin_sum: dict[int, Array] = field(default_factory=dict)
    tuning_twin_n: dict[int, int] = field(default_factory=dict)
    sensor_sum: dict[int, Array] = field(default_factory=dict)
    sensor_gram: dict[int, Array] = field(default_factory=dict)
    sensor_n: dict[int, int] = field(default_factory=dict)
    sensor_tracks: dict[int, TrackCounts] = field(default_factory=dict)
    t_start: float | None = None
    t_end: float = 0.0
    step_end: int = 0
    #: the shards whose sums of some block are missing (an aggregator's): not tested
    missing: frozenset[int] = frozenset()

    @classmethod
    def merged(cls, blocks: list[WindowSums], index: int) -> WindowSums:
        """The sums of consecutive blocks (a sliding window); all sums add."""
        return cls._sum(blocks, index, add_to)

    @classmethod
    def joined(
        cls, shards: dict[int, WindowSums], n_shards: int, missing: frozenset[int] = frozenset()
    ) -> WindowSums:
        """The sums of one block over disjoint ship sets (``shards``, by shard index): every
        sum adds, the track counts interleave (:meth:`TrackCounts.interleaved`); ``missing``
        names the shards absent from it."""
        tracked = ("bank_tracks", "tuning_tracks", "sensor_tracks")
        parts = list(shards.values())

        def sums_only(out: dict[int, Any], key: int, value: Any) -> None:
            if not isinstance(value, TrackCounts):  # those interleave, below
                add_to(out, key, value)

        out = cls._sum(parts, 0, sums_only)
        for name in tracked:
            filters = {l for p in parts for l in getattr(p, name)}
            setattr(out, name, {
                l: TrackCounts.interleaved(
                    {j: getattr(p, name)[l] for j, p in shards.items() if l in getattr(p, name)},
                    n_shards,
                )
                for l in sorted(filters)
            })  # fmt: skip
        starts = [p.t_start for p in parts if p.t_start is not None]
        out.t_start = min(starts) if starts else None
        out.t_end = max((p.t_end for p in parts if p.t_start is not None), default=0.0)
        out.step_end = max((p.step_end for p in parts), default=0)
        out.missing = out.missing | missing
        return out

    @classmethod
    def _sum(
        cls,
        blocks: list[WindowSums],
        index: int,
        put: Callable[[dict[int, Any], int, Any], None],
    ) -> WindowSums:
        def add(dicts: list[dict[int, Any]]) -> dict[int, Any]:
            out: dict[int, Any] = {}
            for d in dicts:
                for k, v in d.items():
                    put(out, k, v)
            return out

        return cls(
            index=index,
            fused_sum=_total([b.fused_sum for b in blocks]),
            fused_gram=_total([b.fused_gram for b in blocks]),
            fused_outer=_total([b.fused_outer for b in blocks]),
            fused_n=sum(b.fused_n for b in blocks),
            bank_sum=add([b.bank_sum for b in blocks]),
            bank_gram=add([b.bank_gram for b in blocks]),
            bank_n=add([b.bank_n for b in blocks]),
            bank_tracks=add([b.bank_tracks for b in blocks]),
            consistency=add([b.consistency for b in blocks]),
            phys_sum=add([b.phys_sum for b in blocks]),
            phys_gram=add([b.phys_gram for b in blocks]),
            phys_n=add([b.phys_n for b in blocks]),
            tuning_sum=add([b.tuning_sum for b in blocks]),
            tuning_n=add([b.tuning_n for b in blocks]),
            tuning_tracks=add([b.tuning_tracks for b in blocks]),
            tuning_twin_sum=add([b.tuning_twin_sum for b in blocks]),
            tuning_twin_n=add([b.tuning_twin_n for b in blocks]),
            sensor_sum=add([b.sensor_sum for b in blocks]),
            sensor_gram=add([b.sensor_gram for b in blocks]),
            sensor_n=add([b.sensor_n for b in blocks]),
            sensor_tracks=add([b.sensor_tracks for b in blocks]),
            t_start=next((b.t_start for b in blocks if b.t_start is not None), None),
            t_end=next((b.t_end for b in reversed(blocks) if b.t_start is not None), 0.0),
            step_end=blocks[-1].step_end if blocks else 0,
            missing=frozenset().union(*(b.missing for b in blocks)),
        )


class WindowRing:
    """The block being filled, the full blocks of the window under way, and the count of
    windows closed.

    Parameters
    ----------
    window : int
        N, samples per window [samples].
    stride : int or None
        Samples per block (between window ends); None = N (tumbling windows) [samples].
    """

    def __init__(self, window: int, stride: int | None) -> None:
        self.stride = stride or window
        if self.stride <= 0 or window % self.stride:
            raise ValueError(f"stride {self.stride} must divide the window N = {window}")
        self.open = WindowSums()
        self.blocks: deque[WindowSums] = deque(maxlen=window // self.stride)
        self.windows_done = 0

    def restarted(self, window: int, stride: int | None) -> WindowRing:
        """An empty ring of another shape that goes on counting this one's windows."""
        ring = WindowRing(window, stride)
        ring.windows_done = self.windows_done
        return ring

    def touch(self, t: float, k: int) -> WindowSums:
        """The open block, with step k at time t [s] as its latest sample."""
        win = self.open
        if win.t_start is None:
            win.t_start = t
        win.t_end, win.step_end = t, k
        return win

    def close_if_full(self) -> WindowSums | None:
        """Close the open block once it holds a stride of samples; the merged window's sums
        once the ring holds a window of blocks, else None."""
        if self.open.fused_n < self.stride:
            return None
        self.blocks.append(self.open)
        self.open = WindowSums()
        if len(self.blocks) < (self.blocks.maxlen or 1):
            return None
        merged = WindowSums.merged(list(self.blocks), self.windows_done)
        self.windows_done += 1
        return merged
