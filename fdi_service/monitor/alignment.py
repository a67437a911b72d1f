"""Step alignment: the batches of every local filter of one step, in step order.

A step is processed when every filter of the grid has reported it, or once a batch
``max_delay_steps`` newer has arrived (:class:`StepAligner`). A source that restarts its step
count, or jumps ahead, is believed only once every filter confirms it.

A publisher may cut a filter's batch of a step in slices of ships (schema version 4,
:func:`~fdi_service.schema.split_slices`). The filter has reported the step when every
slice this reader takes has come (``slices_taken``: all of them, or a shard's); they are
merged into one batch (:func:`~fdi_service.schema.merge_slices`). A step released by the
delay with some slices missing takes the slices that came, and counts the filter's batch
in ``partial``: its missing ships are not tracked that step, as a ship a batch leaves out.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator

from ..schema import EstimateArrays, merge_slices

__all__ = [
    "CONFIRM_STEPS",
    "DESCRIPTOR_WAIT_STEPS",
    "RESTART_GAP",
    "Rejected",
    "StepAligner",
]

log = logging.getLogger(__name__)
#: how long steps wait for filters whose descriptor has not come yet [steps]
DESCRIPTOR_WAIT_STEPS = 100
#: a batch this many steps behind the newest processed step means its source restarted
RESTART_GAP = 50
#: successive steps every filter must send before a restart or a jump of the step count is
#: taken (a replay of old batches, or a bad sender's far-off step, must not reset the tracks)
CONFIRM_STEPS = 5


class Rejected(ValueError):
    """A batch the monitor cannot use; ``reason`` is the drop counter's key."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class StepAligner:
    """The batches waiting for their step, and the last step processed, of one fleet.

    Parameters
    ----------
    fleet : str
        The fleet's name (for messages).
    n_filters : int
        Filters of the grid.
    max_delay_steps : int
        How far a step may lag behind the newest before it is processed [steps].
    slices_taken : callable, optional
        How many of a filter's ``S`` slices of a step this reader takes (default: all S;
        a shard's :meth:`~fdi_service.cluster.shards.ShardSpec.slices_taken`).
    """

    def __init__(
        self,
        fleet: str,
        n_filters: int,
        max_delay_steps: int,
        slices_taken: Callable[[int], int] | None = None,
    ) -> None:
        self.fleet = fleet
        self.n_filters = n_filters
        self.max_delay_steps = max_delay_steps
        self.slices_taken = slices_taken or (lambda count: count)
        self.pending: dict[int, dict[int, EstimateArrays]] = {}
        #: the slices of a filter's step that came so far, while some are missing
        self.parts: dict[int, dict[int, list[EstimateArrays]]] = {}
        #: filters' batches of a step processed with some of their slices missing
        self.partial = 0
        self.last_processed = -1
        #: filters whose batches came from far behind (a restart once all of them do)
        self._stale: dict[int, tuple[int, int]] = {}
        #: filters whose batches came from far ahead (a jump once all of them do)
        self._ahead: dict[int, tuple[int, int]] = {}

    def accept(self, b: EstimateArrays) -> bool:
        """Queue ``b`` for its step; True if it confirmed a restart of the step count (the
        caller resets its tracks: :meth:`restart` has run).

        Raises
        ------
        Rejected
            ``stale_step``, ``future_step``, ``late_step`` or ``duplicate``.
        """
        restarted = False
        if b.step + RESTART_GAP < self.last_processed:
            # a source that restarts sends every filter's steps from the start again; stale
            # or replayed batches must not reset every track (seen in the fuzz test)
            if not _confirmed(self._stale, b, self.n_filters):
                raise Rejected(
                    "stale_step",
                    f"{self.fleet}/{b.filter_id} step {b.step} is {self.last_processed - b.step}"
                    f" steps behind (a restart is taken once every filter sends {CONFIRM_STEPS}"
                    " successive steps of the new count)",
                )
            self.restart(b.step)
            restarted = True
        else:
            self._stale.pop(b.filter_id, None)
        ref = self.last_processed if self.last_processed >= 0 else min(self.pending, default=-1)
        if ref >= 0 and b.step > ref + RESTART_GAP:
            # likewise batches far ahead of the stream: one bad sender's step would make
            # every real step late
            if not _confirmed(self._ahead, b, self.n_filters):
                raise Rejected(
                    "future_step",
                    f"{self.fleet}/{b.filter_id} step {b.step} is {b.step - ref} steps ahead "
                    f"(a jump is taken once every filter sends {CONFIRM_STEPS} successive steps)",
                )
        else:
            self._ahead.pop(b.filter_id, None)
        if b.step <= self.last_processed:
            raise Rejected("late_step", f"{self.fleet}/{b.filter_id} step {b.step} came late")
        slot = self.pending.setdefault(b.step, {})
        if b.filter_id in slot:
            raise Rejected("duplicate", f"{self.fleet}/{b.filter_id} step {b.step} twice")
        want = self.slices_taken(b.slice_count) if b.slice_count > 1 else 1
        if want <= 1:
            slot[b.filter_id] = b if b.slice_count == 1 else merge_slices([b])
            return restarted
        parts = self.parts.setdefault(b.step, {}).setdefault(b.filter_id, [])
        if any(p.slice_index == b.slice_index or p.slice_count != b.slice_count for p in parts):
            raise Rejected(
                "duplicate",
                f"{self.fleet}/{b.filter_id} step {b.step}: slice {b.slice_index} of "
                f"{b.slice_count} twice, or slices of two counts",
            )
        parts.append(b)
        if len(parts) == want:
            slot[b.filter_id] = merge_slices(parts)
            del self.parts[b.step][b.filter_id]
            if not self.parts[b.step]:
                del self.parts[b.step]
        return restarted

    def ready(self, all_described: bool) -> Iterator[tuple[int, dict[int, EstimateArrays]]]:
        """The steps to process now, oldest first; each is marked processed once the caller
        has processed it (asks for the next).

        While some filter's descriptor is still missing (``all_described`` False), its
        batches wait in the bus and come as a replay: the steps are held back (up to
        DESCRIPTOR_WAIT_STEPS) so that they are not late when they come.
        """
        if not self.pending:
            return
        newest = max(self.pending)
        wait = (
            self.max_delay_steps
            if all_described
            else max(self.max_delay_steps, DESCRIPTOR_WAIT_STEPS)
        )
        while self.pending:
            s = min(self.pending)
            if len(self.pending[s]) < self.n_filters and newest - s < wait:
                break
            batches = self.pending.pop(s)
            for l, parts in sorted(self.parts.pop(s, {}).items()):
                batches[l] = merge_slices(parts)  # released by the delay: the slices that came
                self.partial += 1
            yield s, batches
            self.last_processed = s

    def restart(self, step: int) -> None:
        """The source restarted its step count at ``step``: forget the pending steps."""
        log.info(
            "fleet %s: steps restarted at %d after %d; tracks reset",
            self.fleet,
            step,
            self.last_processed,
        )
        self.pending.clear()
        self.parts.clear()
        self.last_processed = -1


def _confirmed(seen: dict[int, tuple[int, int]], b: EstimateArrays, n_filters: int) -> bool:
    """Record ``b`` as evidence of a new step count; True (and forget the evidence) once every
    filter has sent CONFIRM_STEPS successive steps of it, within RESTART_GAP of each other."""
    last, run = seen.get(b.filter_id, (-10, 0))
    seen[b.filter_id] = (b.step, run + 1 if b.step == last + 1 else 1)
    steps = [s for s, _ in seen.values()]
    ok = (
        len(seen) == n_filters
        and all(r >= CONFIRM_STEPS for _, r in seen.values())
        and max(steps) - min(steps) <= RESTART_GAP
    )
    if ok:
        seen.clear()
    return ok
