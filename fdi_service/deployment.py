"""A service's part in a sharded deployment: the runtime's side of :mod:`fdi_service.cluster`.

The runtime's worker hands this class the cluster's messages (partials, calibrations,
liveliness changes, the active aggregator's window marks) in the order they came, so the
monitor is still touched by one thread. Out, through ``put`` (a blocking, reliable put set
by the transport):

- a shard: ``fdi/{fleet}/partials/{K}`` -- its sums of every block (:mod:`.cluster.partials`),
  in block order on one key (Zenoh keeps the order of one publisher's puts on one key);
- the active aggregator: ``fdi/{fleet}/calibration`` -- the signed calibration
  (:mod:`.cluster.signed`), put when it is made and answered to queries;
- every service: ``fdi/{fleet}/windows`` -- a mark after each window's alarms are put (the
  standby's record of what the active one put).

A standby aggregator computes every window as the active one does, from the same partials
and the active one's calibration, stores its reports, serves its API, and puts nothing. When
the active one's token goes (:mod:`.cluster.election`) it puts the alarms of the windows the
active one had not marked, then everything as the active one did.
"""

from __future__ import annotations

import json
import logging
import threading
from collections import defaultdict, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

from .cluster.election import Election
from .cluster.partials import PartialError, decode_partial, encode_partial
from .cluster.shards import ShardSpec
from .cluster.signed import CalibrationMessage, SignatureError, sign, verify
from .monitor import FleetMonitor, Rejected
from .schema import Diagnosis

if TYPE_CHECKING:
    from .runtime import ServiceRuntime

__all__ = ["Deployment", "calibration_key", "partials_key", "windows_key"]

log = logging.getLogger(__name__)
#: an aggregator's diagnoses kept for a takeover, per fleet [windows]
RECENT = 64


def partials_key(fleet: str, shard: int | str) -> str:
    return f"fdi/{fleet}/partials/{shard}"


def calibration_key(fleet: str) -> str:
    return f"fdi/{fleet}/calibration"


def windows_key(fleet: str) -> str:
    return f"fdi/{fleet}/windows"


def shard_token(shard: ShardSpec, instance: str) -> str:
    """A shard's liveliness token: ``fdi/shards/{K}/{instance}``."""
    return f"fdi/shards/{shard.index}/{instance}"


def aggregator_token(rank: str) -> str:
    return f"fdi/aggregators/{rank}"


@dataclass(frozen=True)
class Role:
    """What this process is: one process, shard K of N, or an aggregator of N shards."""

    kind: Literal["single", "shard", "aggregator"]
    shard: ShardSpec | None = None
    n_shards: int = 0


class Deployment:
    """The runtime's side of a sharded deployment (module docstring).

    Parameters
    ----------
    runtime : ServiceRuntime
    role : Role
    key : bytes
        The deployment's shared key (``--cluster-key-file``).
    block_steps : int
        Steps per block (an aggregator's; the shards take it from the calibration).
    rank : str
        An aggregator's rank (:func:`fdi_service.cluster.election.rank_name`).
    """

    def __init__(
        self,
        runtime: ServiceRuntime,
        role: Role,
        key: bytes,
        block_steps: int,
        rank: str = "",
    ) -> None:
        self.rt = runtime
        self.role = role
        self.key = key
        self.block_steps = block_steps
        self.election = Election(rank) if role.kind == "aggregator" else None
        #: reliable put (the transport's); None: nowhere
        self.put: Callable[[str, bytes], None] | None = None
        #: asks the active aggregator for a fleet's calibration (the transport's)
        self.ask_calibration: Callable[[str], None] = lambda _fleet: None
        self._lock = threading.Lock()
        #: the signed calibration of each fleet as this process put or took it
        self.calibrations: dict[str, bytes] = {}
        self._made: dict[str, object] = {}  # the CalibrationInfo each message was made of
        #: a shard's: calibrations of fleets whose descriptors have not come yet
        self._waiting: dict[str, CalibrationMessage] = {}
        #: an aggregator's: the last window the active one marked, per fleet
        self.marked: dict[str, int] = {}
        self.recent: dict[str, deque[Diagnosis]] = defaultdict(lambda: deque(maxlen=RECENT))
        self.shards_alive: dict[int, set[str]] = defaultdict(set)
        self.partials_out = 0
        self.partials_in = 0
        self.takeovers = 0

    # ---------------------------------------------------------------- what we are
    @property
    def active(self) -> bool:
        """Whether this process puts its results (a standby aggregator does not)."""
        return self.election is None or self.election.is_active

    def describe(self) -> dict[str, Any]:
        """The role, for /health."""
        r = self.role
        out: dict[str, Any] = {"role": r.kind, "partials_out": self.partials_out}
        if r.shard is not None:
            out["shard"] = str(r.shard)
        if self.election is not None:
            out.update(
                active=self.active,
                aggregators=sorted(self.election.peers),
                shards=r.n_shards,
                shards_alive=sorted(self.up),
                partials_in=self.partials_in,
                takeovers=self.takeovers,
            )
        return out

    @property
    def up(self) -> set[int]:
        """The shards with a liveliness token up."""
        return {k for k, v in self.shards_alive.items() if v}

    def problems(self) -> list[str]:
        """An aggregator's shards that are down (their windows are incomplete)."""
        if self.election is None:
            return []
        down = sorted(set(range(self.role.n_shards)) - self.up)
        if not down:
            return []
        return [
            f"shard(s) {down} of {self.role.n_shards} down: windows are reported incomplete "
            "(not tested) until every shard gives its sums"
        ]

    # ---------------------------------------------------------------- the worker's calls
    def handle(self, kind: str, key: str, payload: bytes) -> None:
        """One cluster message, in the worker thread."""
        if kind == "partial":
            self._partial(payload)
        elif kind == "calibration":
            self._calibration(payload)
        elif kind in ("shard+", "shard-"):
            self._shard_token(key, kind == "shard+")
        elif kind in ("aggregator+", "aggregator-"):
            self._aggregator_token(key, kind == "aggregator+")
        elif kind == "window":
            self._window_mark(payload)

    def committed(self, fm: FleetMonitor) -> None:
        """After a commit, under the monitor's lock: a shard's blocks to put, an
        aggregator's new calibration to hand out."""
        role = fm.aggregator
        if role is not None and role.alive != self.up:  # a fleet newer than the tokens
            role.alive = self.up
            if role.joiner is not None:
                role.joiner.alive = set(self.up)
        if fm.shard is not None:
            for p in fm.shard.take():
                self._put(partials_key(fm.fleet, p.shard), encode_partial(p))
                self.partials_out += 1
            if fm.fleet in self._waiting:
                self._adopt(fm, self._waiting.pop(fm.fleet))
        if role is None or fm.calibration is None or self._made.get(fm.fleet) is fm.calibration:
            return
        self._made[fm.fleet] = fm.calibration
        first = fm.last_processed // self.block_steps + 2
        role.block_steps = self.block_steps
        role.begin(first)
        msg = CalibrationMessage(
            fm.fleet, first, self.block_steps, fm.cfg.as_dict(), fm.export_state(),
            self.rt.instance,
        )  # fmt: skip
        self.calibrations[fm.fleet] = sign(self.key, msg)
        if self.active:
            self._put(calibration_key(fm.fleet), self.calibrations[fm.fleet])
        log.info("fleet %s: calibrated; the shards sum from block %d", fm.fleet, first)

    def announced(self, d: Diagnosis) -> None:
        """After a window's alarms were put (or, on a standby, would have been)."""
        self.recent[d.fleet].append(d)
        if self.active:
            self._mark(d)

    def fleet_added(self, fleet: str) -> None:
        """A fleet's first descriptor: a shard or standby asks for its calibration."""
        if self.role.kind == "shard" or not self.active:
            self.ask_calibration(fleet)

    # ---------------------------------------------------------------- messages
    def _partial(self, payload: bytes) -> None:
        rt = self.rt
        try:
            p = decode_partial(payload)
        except PartialError as exc:
            rt.counters.drop(exc.reason, str(exc))
            return
        self.partials_in += 1
        with rt.locked():
            fm = rt.monitor.fleets.get(p.fleet)
            if fm is None:
                rt.counters.drop("unknown_fleet", f"a partial of fleet {p.fleet!r}")
                return
            try:
                diagnoses = fm.take_partial(p)
            except Rejected as r:
                rt.counters.drop(r.reason, str(r))
                return
        rt.committed(diagnoses)

    def _calibration(self, payload: bytes) -> None:
        rt = self.rt
        try:
            m = verify(self.key, payload)
        except SignatureError as exc:
            rt.counters.drop("bad_calibration", str(exc))
            return
        if self.election is not None and self.active:
            return  # ours (or a stale one): the active aggregator keeps its own
        with rt.locked():
            if self.calibrations.get(m.fleet) == payload:
                return
            fm = rt.monitor.fleets.get(m.fleet)
            if fm is None:
                self._waiting[m.fleet] = m
                self.calibrations[m.fleet] = payload
                return
            self.calibrations[m.fleet] = payload
            self._adopt(fm, m)
        rt.committed([])

    def _adopt(self, fm: FleetMonitor, m: CalibrationMessage) -> None:
        """Take the active aggregator's calibration (a shard's, or a standby's)."""
        if fm.shard is not None:
            ok = fm.shard.adopt(fm, m)
        elif fm.aggregator is not None:
            ok = fm.restore_state(m.state, summary="calibration taken from the active aggregator")
            if ok:
                fm.aggregator.block_steps = m.block_steps
                fm.aggregator.begin(m.first_block)
                self._made[fm.fleet] = fm.calibration
        else:
            return
        if ok:
            log.info("fleet %s: calibration of %s taken, from block %d", fm.fleet, m.sender,
                     m.first_block)  # fmt: skip
        else:
            self.rt.counters.drop(
                "bad_calibration", f"fleet {fm.fleet}: the calibration does not fit these options"
            )

    def _shard_token(self, key: str, alive: bool) -> None:
        parts = key.split("/")  # fdi/shards/{K}/{instance}
        if len(parts) != 4 or not parts[2].isdigit():
            return
        k, who = int(parts[2]), parts[3]
        (self.shards_alive[k].add if alive else self.shards_alive[k].discard)(who)
        up = self.up
        rt = self.rt
        diagnoses: list[Diagnosis] = []
        with rt.locked():
            for fm in rt.monitor.fleets.values():
                diagnoses += fm.shards_alive(up)
        rt.committed(diagnoses)

    def _aggregator_token(self, key: str, alive: bool) -> None:
        if self.election is None:
            return
        rank = key.rsplit("/", 1)[-1]
        if not self.election.seen(rank, alive) or not self.active:
            return
        self.takeovers += 1
        log.warning("aggregator %s is now the active one", self.election.me)
        self._take_over()

    def _window_mark(self, payload: bytes) -> None:
        try:
            m = json.loads(payload)
            fleet, index = str(m["fleet"]), int(m["window_index"])
        except (ValueError, KeyError, TypeError):
            return
        if index > self.marked.get(fleet, -1):
            self.marked[fleet] = index

    # ---------------------------------------------------------------- takeover
    def _take_over(self) -> None:
        """Put what the failed active one had not: the alarms of the windows it had not
        marked, the calibration, every filter's health."""
        rt = self.rt
        for fleet, recent in self.recent.items():
            last = self.marked.get(fleet, -1)
            for d in recent:
                if d.window_index > last:
                    rt.publish_alarms(d)
                    self._mark(d)
        for fleet, blob in self.calibrations.items():
            self._put(calibration_key(fleet), blob)
        rt.publish_health()

    def _mark(self, d: Diagnosis) -> None:
        body = json.dumps({"fleet": d.fleet, "window_index": d.window_index,
                           "alarm": d.alarm, "instance": self.rt.instance})  # fmt: skip
        self.marked[d.fleet] = max(self.marked.get(d.fleet, -1), d.window_index)
        self._put(windows_key(d.fleet), body.encode())

    def _put(self, key: str, body: bytes) -> None:
        if self.put is not None:
            self.put(key, body)
