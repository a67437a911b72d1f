"""Which of several aggregators is active: the oldest whose liveliness token is up.

Each aggregator declares the token ``fdi/aggregators/{rank}``, its rank being its start time
[ns] (zero-padded) and its instance name, so that the names sort by age. Every aggregator
sees the same set of tokens and so agrees on the active one without a vote; an aggregator
that restarts comes back the youngest and stays standby (no flapping back). When the active
one dies (its session ends: kill -9, a lost host), Zenoh withdraws its token and the next
oldest is active.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

__all__ = ["Election", "rank_name"]


def rank_name(instance: str, started_ns: int | None = None) -> str:
    """An aggregator's rank: its start time [ns], 20 digits, then its instance name."""
    t = time.time_ns() if started_ns is None else started_ns
    return f"{t:020d}-{instance}"


@dataclass
class Election:
    """The aggregators alive, as this one sees them; ``me`` is this one's rank."""

    me: str
    peers: set[str] = field(default_factory=set)

    def __post_init__(self) -> None:
        self.peers.add(self.me)

    def seen(self, rank: str, alive: bool) -> bool:
        """A token came (alive) or went; returns whether this aggregator's being active
        changed."""
        was = self.is_active
        if alive:
            self.peers.add(rank)
        elif rank != self.me:
            self.peers.discard(rank)
        return self.is_active != was

    @property
    def active(self) -> str:
        return min(self.peers)

    @property
    def is_active(self) -> bool:
        return self.active == self.me
