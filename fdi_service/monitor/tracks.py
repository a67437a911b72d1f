"""Per-ship state of one fleet: ship slots, the track rings every test reads, the fused-track log.

Ships are kept in slots sorted by id (:class:`ShipSlots`); :class:`TrackRings` holds the last
steps of every (filter, ship) track; :class:`FusedTrackLog` keeps every ship's fused position
every ``TRACK_EVERY`` steps for the API's tracks and the dashboard.
"""

from __future__ import annotations

from collections import deque
from typing import TypeVar

import numpy as np
import numpy.typing as npt

from ..core.consistency import WHITENESS_LAGS, whiten_logdet
from ..core.fusion import weights, wrap_angle
from ..core.surrogate import HISTORY

__all__ = [
    "TRACK_EVERY",
    "TRACK_STEPS",
    "WLAG",
    "FusedTrackLog",
    "PushItem",
    "ShipSlots",
    "TrackRings",
]

_G = TypeVar("_G", bound=np.generic)
Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
#: one row's batch for :meth:`TrackRings.push_rows`: row, slots, y_pred, innovation,
#: innovation_cov, u, measured (None: every ship had a report)
PushItem = tuple[
    int, npt.NDArray[np.intp], Array, Array, Array, Array, npt.NDArray[np.bool_] | None
]
#: the whitened-innovation ring's depth: the largest whiteness lag
WLAG = max(WHITENESS_LAGS)
#: the fused track of every ship is kept every TRACK_EVERY steps, TRACK_STEPS records
TRACK_EVERY = 5
TRACK_STEPS = 240


def _as_slice(idx: npt.NDArray[np.intp]) -> slice | npt.NDArray[np.intp]:
    """``idx`` as a slice when it is a run of consecutive slots (the usual batch: every ship
    of a cell in slot order), so that the rings are shifted in place instead of gathered and
    scattered (a third of the ring cost at 1,000 ships)."""
    n = idx.size
    if n and idx[-1] - idx[0] == n - 1 and (n < 2 or bool(np.all(np.diff(idx) == 1))):
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


class TrackRings:
    """The last steps of every (row, ship) track: outputs, innovations, inputs, whitened
    innovations, and how many contiguous steps each track has.

    A row is a local filter of :class:`~fdi_service.monitor.FleetMonitor` (or a what-if
    variant of one: :meth:`replicate`).
    Index ``HISTORY`` of ``hy``/``he``/``hu`` (``WLAG`` of ``hw``) is the current step.
    """

    def __init__(self, n_rows: int) -> None:
        self.hy = np.zeros((n_rows, 0, HISTORY + 1, 3))  # heading unwrapped along the track
        self.he = np.zeros((n_rows, 0, HISTORY + 1, 3))
        self.hu = np.zeros((n_rows, 0, HISTORY + 1, 3))
        self.hw = np.zeros((n_rows, 0, WLAG + 1, 3))
        #: whether each step of the ring had a report (z = y_pred + innovation is one)
        self.hm = np.zeros((n_rows, 0, HISTORY + 1), bool)
        #: log det S of each track's latest step (the filter's own S, declared channels)
        self.logdet = np.zeros((n_rows, 0))
        self.last_step = np.zeros((n_rows, 0), np.int64)
        self.run = np.zeros((n_rows, 0), np.int64)

    def grow(self, n_new: int, order: npt.NDArray[np.intp]) -> None:
        """Add ``n_new`` ship slots, then reorder the slots by ``order``."""

        def grow(a: npt.NDArray[_G], fill: float) -> npt.NDArray[_G]:
            extra = np.full((a.shape[0], n_new, *a.shape[2:]), fill, a.dtype)
            return np.concatenate([a, extra], axis=1)[:, order]

        self.hy = grow(self.hy, 0.0)
        self.he = grow(self.he, 0.0)
        self.hu = grow(self.hu, 0.0)
        self.hw = grow(self.hw, 0.0)
        self.hm = grow(self.hm, False)
        self.logdet = grow(self.logdet, 0.0)
        self.last_step = grow(self.last_step, -2)
        self.run = grow(self.run, 0)

    def replicate(self, row: int, n: int) -> TrackRings:
        """``n`` copies of row ``row`` (what-if variants of one filter start from its past)."""
        out = TrackRings(n)
        for name in ("hy", "he", "hu", "hw", "hm", "logdet", "last_step", "run"):
            setattr(out, name, np.repeat(getattr(self, name)[row : row + 1], n, axis=0))
        return out

    def reset(self) -> None:
        """Every track starts anew at its next step."""
        self.last_step[:] = -2
        self.run[:] = 0

    def push(
        self,
        row: int,
        idx: npt.NDArray[np.intp],
        k: int,
        y_pred: Array,
        innovation: Array,
        innovation_cov: Array,
        u: Array,
        measured: npt.NDArray[np.bool_] | None = None,
    ) -> Array:
        """Append step ``k`` of row ``row`` for the ships in slots ``idx`` (n,); ``measured``
        (n,) says which had a report (default all).

        Returns the measurements z = y_pred + innovation (n, 3), heading unwrapped like the
        outputs.
        """
        return self.push_rows([(row, idx, y_pred, innovation, innovation_cov, u, measured)], k)[0]

    def push_rows(self, items: list[PushItem], k: int) -> list[Array]:
        """:meth:`push` of several rows' batches of step ``k`` (row, slots, y_pred,
        innovation, innovation_cov, u, measured), in any order; their z, in that order.

        Consecutive rows whose batches cover the same slots (every filter of a cell layout
        whose cells overlap tracks the same ships) are shifted and whitened as one block:
        a step costs numpy's per-call overhead once, not once per filter.
        """
        order = sorted(range(len(items)), key=lambda i: items[i][0])
        out: list[Array] = [np.zeros((0, 3))] * len(items)
        i = 0
        while i < len(order):
            first = items[order[i]]
            sel = _as_slice(first[1])
            j = i + 1
            while (
                j < len(order)
                and items[order[j]][0] == items[order[j - 1]][0] + 1
                and (items[order[j]][1] is first[1] or _same_slots(sel, items[order[j]][1]))
            ):
                j += 1
            block = [items[o] for o in order[i:j]]
            rows = slice(first[0], first[0] + j - i)
            n = first[1].size
            measured = [np.ones(n, bool) if it[6] is None else it[6] for it in block]
            z = self._push_block(
                rows,
                sel,
                k,
                _stacked([it[2] for it in block]),
                _stacked([it[3] for it in block]),
                _stacked([it[4] for it in block]),
                _stacked([it[5] for it in block]),
                _stacked(measured),
            )
            for g, o in enumerate(order[i:j]):
                out[o] = z[g]
            i = j
        return out

    def _push_block(
        self,
        rows: slice,
        sel: slice | npt.NDArray[np.intp],
        k: int,
        y_pred: Array,
        innovation: Array,
        innovation_cov: Array,
        u: Array,
        measured: npt.NDArray[np.bool_],
    ) -> Array:
        """Append step k for rows ``rows`` on slots ``sel``: arrays (G, n, ...) over the
        G rows; z (G, n, 3)."""
        contig = self.last_step[rows, sel] == k - 1
        self.run[rows, sel] = np.where(contig, self.run[rows, sel] + 1, 1)
        self.last_step[rows, sel] = k
        for ring in (self.hy, self.he, self.hu, self.hw, self.hm):
            if isinstance(sel, slice):  # a view: shift in place (numpy buffers the overlap)
                ring[rows, sel, :-1] = ring[rows, sel, 1:]
            else:
                r = ring[rows, sel]
                r[:, :, :-1] = r[:, :, 1:]
                ring[rows, sel] = r
        y = y_pred.copy()
        prev_psi = self.hy[rows, sel, HISTORY - 1, 2]
        y[..., 2] = np.where(contig, prev_psi + wrap_angle(y[..., 2] - prev_psi), y[..., 2])
        self.hy[rows, sel, HISTORY] = y
        self.he[rows, sel, HISTORY] = innovation
        self.hu[rows, sel, HISTORY] = u
        self.hm[rows, sel, HISTORY] = measured
        self.hw[rows, sel, WLAG], self.logdet[rows, sel] = whiten_logdet(innovation, innovation_cov)
        return y + innovation


def _stacked(arrays: list[npt.NDArray[_G]]) -> npt.NDArray[_G]:
    """``np.stack(arrays)``; one array as a view with a leading axis of 1 (no copy)."""
    return arrays[0][None] if len(arrays) == 1 else np.stack(arrays)


def _same_slots(sel: slice | npt.NDArray[np.intp], idx: npt.NDArray[np.intp]) -> bool:
    """Whether slots ``idx`` are ``sel`` (a run of slots or an index array)."""
    if isinstance(sel, slice):
        return (
            idx.size == sel.stop - sel.start
            and bool(idx.size)
            and int(idx[0]) == sel.start
            and isinstance(_as_slice(idx), slice)
        )
    return sel.shape == idx.shape and bool(np.array_equal(sel, idx))


class ShipSlots:
    """The ship ids of a fleet in slots, in the order they first came; new ids grow the rings
    of ``rings`` at the end.

    Slots never move: the reference period keys its rows by slot (the tracks of the lag
    products) and the twins keep their states by slot, so a ship that appears later must not
    shift the others (recorded traffic brings ships all the time; the simulator's all come in
    the first step, in id order).
    """

    def __init__(self, rings: TrackRings) -> None:
        self.rings = rings
        #: the ship id of each slot
        self.ship_ids = np.zeros(0, np.int64)
        self._by_id = np.zeros(0, np.intp)  # the slots sorted by their ids

    def find(self, ids: IntArray) -> npt.NDArray[np.intp]:
        """The slots of known ``ids`` (KeyError for an unknown one)."""
        sorted_ids = self.ship_ids[self._by_id]
        pos = np.minimum(np.searchsorted(sorted_ids, ids), max(sorted_ids.size - 1, 0))
        if ids.size and (sorted_ids.size == 0 or not np.all(sorted_ids[pos] == ids)):
            raise KeyError("unknown ship id")
        return self._by_id[pos].astype(np.intp)

    def slots(self, ids: IntArray) -> npt.NDArray[np.intp]:
        """The slots of ``ids``, adding the ids not seen before."""
        sorted_ids = self.ship_ids[self._by_id]
        pos = np.minimum(np.searchsorted(sorted_ids, ids), max(sorted_ids.size - 1, 0))
        known = sorted_ids[pos] == ids if sorted_ids.size else np.zeros(ids.size, bool)
        if not known.all():
            new = np.unique(ids[~known])
            n = self.ship_ids.size
            self.rings.grow(new.size, np.arange(n + new.size, dtype=np.intp))
            self.ship_ids = np.concatenate([self.ship_ids, new])
            self._by_id = np.argsort(self.ship_ids, kind="stable").astype(np.intp)
        return self.find(ids)


class FusedTrackLog:
    """Every ship's fused position every TRACK_EVERY steps, the last TRACK_STEPS records."""

    def __init__(self) -> None:
        #: (step, time, ship ids, (n, 3) x, y, psi) records
        self.records: deque[tuple[int, float, IntArray, Array]] = deque(maxlen=TRACK_STEPS)

    def log(
        self,
        t: float,
        k: int,
        rings: TrackRings,
        ship_ids: IntArray,
        centres: Array,
        spread: float,
    ) -> None:
        """The fused estimate of every ship some filter reported at step k (from the rings:
        their current outputs, heading unwrapped, which is all one to sin and cos)."""
        have = (rings.last_step == k).T  # (ns, L)
        y = rings.hy[:, :, HISTORY]  # (L, ns, 3)
        ships = np.nonzero(have.any(axis=1))[0]
        if not ships.size:
            return
        h = have[ships]
        pos = np.einsum("ml,lmc->mc", h, y[:, ships, :2]) / h.sum(axis=1, keepdims=True)
        w = weights(pos, centres, spread, h)  # (m, L)
        xy = np.einsum("ml,lmc->mc", w, y[:, ships, :2])
        # heading: the weighted mean direction (headings wrap)
        psi = np.arctan2(
            np.einsum("ml,lm->m", w, np.sin(y[:, ships, 2])),
            np.einsum("ml,lm->m", w, np.cos(y[:, ships, 2])),
        )
        self.records.append((k, t, ship_ids[ships].copy(), np.column_stack([xy, psi])))

    def tracks(self, ship: int | None = None) -> dict[int, Array]:
        """Recent fused positions per ship: (n, 4) rows of time [s], x [m], y [m], psi [rad]."""
        if not self.records:
            return {}
        ids = np.concatenate([r[2] for r in self.records])
        rows = np.concatenate(
            [np.column_stack([np.full(r[2].size, r[1]), r[3]]) for r in self.records]
        )
        if ship is not None:
            keep = ids == ship
            ids, rows = ids[keep], rows[keep]
        order = np.argsort(ids, kind="stable")  # by ship, oldest first within each
        ids, rows = ids[order], rows[order]
        cuts = np.flatnonzero(np.diff(ids)) + 1
        return (
            {int(g[0]): r for g, r in zip(np.split(ids, cuts), np.split(rows, cuts), strict=True)}
            if ids.size
            else {}
        )
