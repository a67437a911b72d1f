"""Which descriptor of each filter applies: the rule of :meth:`FleetMonitor.add_descriptor`.

Before a calibration a descriptor is taken as it comes. Once the fleet is calibrated, one
that differs from the descriptor the calibration was made for is an event, not an order:
any peer can put one, and one put by mistake used to leave the whole fleet blind for a new
reference period. It is logged, counted and held while the filter stays monitored on the
calibrated descriptor; it is confirmed -- to be applied, and the fleet recalibrated -- when
the filter's own source puts the same descriptor again at least ``confirm_steps`` steps
later (sources republish theirs, the simulator every 200 steps), or applied when a
recalibration is asked for. The calibrated descriptor put again withdraws the held one.
"""

from __future__ import annotations

import logging
from typing import Any, Literal, NamedTuple

from ..schema import FilterDescriptor
from . import state as saved

__all__ = ["DescriptorGate", "Held"]

log = logging.getLogger(__name__)


class Held(NamedTuple):
    """A changed descriptor not applied yet: it, the step it came at, what changed."""

    descriptor: FilterDescriptor
    step: int
    what: str


class DescriptorGate:
    """The descriptors a calibration was made for, and the changed ones held (module
    docstring)."""

    def __init__(self, fleet: str) -> None:
        self.fleet = fleet
        #: descriptor keys the calibration was made for (empty: none; every one applies)
        self.calibrated_for: dict[int, dict[str, Any]] = {}
        self.pending: dict[int, Held] = {}
        #: changed descriptors seen since start (applied or not)
        self.changes = 0

    def calibrated(self, descriptors: dict[int, FilterDescriptor]) -> None:
        """The calibration is made for ``descriptors``."""
        self.calibrated_for = {l: saved.descriptor_key(d) for l, d in descriptors.items()}

    def offer(
        self,
        d: FilterDescriptor,
        current: FilterDescriptor | None,
        step: int,
        confirm_steps: int,
    ) -> Literal["apply", "hold", "confirm"]:
        """What to do with descriptor ``d`` of its filter at ``step``: apply it, hold it (it
        changes a calibrated filter: ``current`` is the one in force), or apply it and
        recalibrate (its source confirmed it)."""
        l, key = d.filter_id, saved.descriptor_key(d)
        known = self.calibrated_for.get(l)
        if known is None or known == key:
            if self.pending.pop(l, None) is not None:
                log.warning(
                    "fleet %s filter %d: the calibrated descriptor again: the pending change "
                    "is withdrawn",
                    self.fleet,
                    l,
                )
            return "apply"
        held = self.pending.get(l)
        if held is None or saved.descriptor_key(held.descriptor) != key:
            what = changes(current, d)
            self.pending[l] = Held(d, step, what)
            self.changes += 1
            log.warning(
                "fleet %s filter %d: a changed descriptor (%s) at step %d: kept on the "
                "calibrated one until its source puts it again after %d steps, or a "
                "recalibration is asked for",
                self.fleet,
                l,
                what,
                step,
                confirm_steps,
            )
            return "hold"
        if step - held.step < confirm_steps:
            return "hold"
        log.warning(
            "fleet %s filter %d: the changed descriptor (%s) confirmed by its source at step "
            "%d; calibrating anew",
            self.fleet,
            l,
            held.what,
            step,
        )
        del self.pending[l]
        return "confirm"

    def take_pending(self) -> list[FilterDescriptor]:
        """The held descriptors, now to be applied (a recalibration was asked for)."""
        out = [h.descriptor for h in self.pending.values()]
        self.pending = {}
        return out


def changes(old: FilterDescriptor | None, new: FilterDescriptor) -> str:
    """What differs between two descriptors of a filter, in one line (at most 3 fields)."""
    if old is None:
        return "no earlier descriptor"
    a, b = old.model_dump(), new.model_dump()
    diffs = []
    for k in sorted(set(a) | set(b)):
        if a.get(k) == b.get(k):
            continue
        if isinstance(a.get(k), dict) and isinstance(b.get(k), dict):
            diffs += [
                f"{k}.{p} {a[k].get(p)} -> {b[k].get(p)}"
                for p in sorted(set(a[k]) | set(b[k]))
                if a[k].get(p) != b[k].get(p)
            ]
        else:
            diffs.append(f"{k} changed")
    return ", ".join(diffs[:3]) + (f" and {len(diffs) - 3} more" if len(diffs) > 3 else "")
