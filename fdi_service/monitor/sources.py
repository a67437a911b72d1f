"""Which publisher's batches a filter takes: the rule of :meth:`FleetMonitor._accept`.

A batch of schema version 3 carries its publisher's source id (random per process; 0 in
versions 1 and 2, "not said"). The first source seen for a filter is the filter's source.
A batch of the same filter from another source is a *second source* -- a second simulator
or tracker started on the fleet's name by mistake, or a peer replaying an old recording.
Its step counter, grid and ships are not the first's: mixing the two once left a fleet in
a loop of restarts, and calibrated a reference of "steps 2200-7058" on both at once. So the
second source's batches are dropped (``other_source``), counted, and reported while it
publishes; the filter keeps its source and its calibration.

A publisher that restarts comes back with a new source id and the old one falls silent.
The new source takes the filter over after a run of ``takeover_steps`` of its steps (each
within RUN_GAP of the one before) with no batch of the old source's own run in between;
while both publish, the count starts over at every batch of the first, so a second live
source never takes over, and batches at random steps (forged, replayed) never make a run.
A takeover is reported; the fleet then restarts its tracks and, when the filter was in its
reference period, the period starts anew, so that no calibration spans two sources.

Each filter has its own source because the filters of one fleet may run in separate
processes (one per cell, on separate hosts): the rule compares publishers of one filter.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Literal

from .alignment import RESTART_GAP

__all__ = ["MAX_OTHERS", "OtherSource", "SourceGate"]

log = logging.getLogger(__name__)
#: other sources remembered per fleet; beyond, the least recently seen is forgotten (a peer
#: that invents a source id per batch must not grow the service)
MAX_OTHERS = 16
#: the largest step gap inside a run of one source's batches of a filter [steps]
RUN_GAP = RESTART_GAP


@dataclass
class OtherSource:
    """A source that publishes batches of filters another source holds."""

    source: int
    #: the filters it publishes, with its batches dropped for each
    batches: dict[int, int] = field(default_factory=dict)
    #: its last step [steps] (its own counter)
    last_step: int = -1
    #: the gate's batch count at its last batch (how recent it is)
    last_seen: int = 0

    @property
    def total(self) -> int:
        """Its batches dropped, over every filter."""
        return sum(self.batches.values())


class SourceGate:
    """Each filter's source, and the other sources seen (module docstring).

    Parameters
    ----------
    fleet : str
        The fleet's name (for the log).
    takeover_steps : int
        Steps of another source, with none of the filter's source between them, after which
        it takes the filter over [steps].
    """

    def __init__(self, fleet: str, takeover_steps: int) -> None:
        self.fleet = fleet
        self.takeover_steps = takeover_steps
        #: each filter's source
        self.current: dict[int, int] = {}
        self.others: dict[int, OtherSource] = {}
        #: takeovers since start
        self.switches = 0
        #: batches offered since start (the clock of OtherSource.last_seen)
        self.seen = 0
        # per filter, per other source: its last step and the length of its run of steps
        # since the filter's source last sent one of its own run
        self._alone: dict[int, dict[int, tuple[int, int]]] = {}
        #: each filter's source's last step
        self._last: dict[int, int] = {}

    def offer(self, filter_id: int, source: int, step: int) -> Literal["take", "drop", "switch"]:
        """What to do with a batch of ``filter_id`` from ``source`` at ``step``: take it, drop
        it (another source holds the filter), or take it as the filter's new source (the
        caller restarts the filter's tracks and, in a reference period, the period).

        Only a run counts: a step within RUN_GAP after the same source's previous step of
        the filter. The other source's run towards a takeover starts again at a step out of
        its run; the filter's source interrupts it only with a step in its own run, so that
        neither batches at forged or replayed steps nor a peer that claimed the filter with
        one stray batch before its real publisher can hold a filter.
        """
        self.seen += 1
        cur = self.current.setdefault(filter_id, source)
        if source == cur:
            last = self._last.get(filter_id)
            self._last[filter_id] = step
            if last is None or _in_run(last, step):
                self._alone.pop(filter_id, None)
            return "take"
        runs = self._alone.setdefault(filter_id, {})
        last, n = runs.get(source, (None, 0))
        if last is None or not (_in_run(last, step) or step == last):
            n = 1
        elif step != last:
            n += 1
        if n >= self.takeover_steps:
            self._take_over(filter_id, source, cur)
            self._last[filter_id] = step
            return "switch"
        runs[source] = (step, n)
        other = self.others.get(source)
        if other is None:
            if len(self.others) >= MAX_OTHERS:
                self._forget(min(self.others.values(), key=lambda o: o.last_seen).source)
            other = self.others[source] = OtherSource(source)
            log.warning(
                "fleet %s filter %d: a second source (%s) publishes its batches; they are "
                "dropped as other_source (the filter's source is %s)",
                self.fleet,
                filter_id,
                source_name(source),
                source_name(cur),
            )
        other.batches[filter_id] = other.batches.get(filter_id, 0) + 1
        other.last_step = step
        other.last_seen = self.seen
        return "drop"

    def _forget(self, source: int) -> None:
        del self.others[source]
        for runs in self._alone.values():
            runs.pop(source, None)

    def _take_over(self, filter_id: int, source: int, old: int) -> None:
        self.current[filter_id] = source
        self.switches += 1
        self._alone.pop(filter_id, None)
        other = self.others.get(source)
        if other is not None:
            other.batches.pop(filter_id, None)
            if not other.batches:
                del self.others[source]
        log.warning(
            "fleet %s filter %d: source %s took over from %s, silent for %d steps",
            self.fleet,
            filter_id,
            source_name(source),
            source_name(old),
            self.takeover_steps,
        )

    def is_active(self, other: OtherSource, n_filters: int) -> bool:
        """Whether ``other`` published within the last ``takeover_steps`` steps' worth of
        batches (``n_filters`` per step)."""
        return self.seen - other.last_seen < self.takeover_steps * max(n_filters, 1)

    def newest_first(self) -> list[OtherSource]:
        """Every other source remembered, the most recently seen first."""
        return sorted(self.others.values(), key=lambda o: -o.last_seen)

    def active(self, n_filters: int) -> list[OtherSource]:
        """The other sources publishing now (:meth:`is_active`), newest first."""
        return [o for o in self.newest_first() if self.is_active(o, n_filters)]


def _in_run(last: int, step: int) -> bool:
    """Whether ``step`` continues a run whose previous step was ``last``."""
    return last < step <= last + RUN_GAP


def source_name(source: int) -> str:
    """How a source id is shown: 16 hex digits, or "unnamed" for 0 (version-1/2 batches)."""
    return "unnamed" if source == 0 else f"{source:016x}"
