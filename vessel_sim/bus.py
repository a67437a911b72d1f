"""Zenoh side of the simulator: publish descriptors, estimates and truth; take fault commands.

- descriptors are put on ``fleet/{fleet}/filters/{l}/descriptor`` at start and every
  ``descriptor_every`` steps, and answered by a queryable on the same keys;
- estimate batches (binary) on ``fleet/{fleet}/filters/{l}/estimates``, reliable, with
  blocking congestion control so a slow monitor slows the simulator instead of losing data;
  with ``slices`` N > 1 each batch is cut in N slices of ships (schema version 4), slice s on
  ``.../estimates/N/s``, so that shard K of N receives slice K only;
- ground truth (JSON, evaluation only) on ``fleet/{fleet}/ships/{ship}/truth``;
- fault commands: a queryable on ``fleet/{fleet}/control/faults`` (a query carrying a
  FaultCommand as JSON payload is answered with the FaultAck), and plain puts on that key.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from pydantic import ValidationError

from fdi_service.schema import (
    FaultAck,
    FaultCommand,
    ShipTruth,
    check_slice_count,
    descriptor_key,
    encode_estimates,
    estimates_key,
    faults_key,
    new_source_id,
    split_slices,
    truth_key,
)

from .fleet import Fleet
from .mixed import MixedFleet
from .replay import Replay, ReplayStep

log = logging.getLogger(__name__)


class SimulatorBus:
    """Runs a :class:`Fleet` (or a :class:`~vessel_sim.mixed.MixedFleet`) and publishes it
    over one Zenoh session."""

    def __init__(
        self,
        conf: Any,
        fleet: Fleet | MixedFleet | Replay,
        *,
        publish_truth: bool = True,
        descriptor_every: int = 200,
        fault_injection: str | None = None,
        slices: int = 1,
    ) -> None:
        self.conf = conf
        #: the slices each filter's batch of a step is cut in (1: whole batches)
        self.slices = check_slice_count(slices)
        self.fleet = fleet
        #: None: fault commands are applied; else why they are refused (--fault-injection)
        self.faults_refused = fault_injection
        self.publish_truth = publish_truth
        self.descriptor_every = descriptor_every
        self.lock = threading.Lock()  # the fleet is stepped and faulted from two threads
        #: this run's source id in every batch: a second simulator on the fleet is told apart
        self.source = new_source_id()
        self._session: Any = None
        self._entities: list[Any] = []
        self._pubs: list[list[Any]] = []  # per filter, per slice
        self.acks: list[FaultAck] = []

    def __enter__(self) -> SimulatorBus:
        import zenoh

        name = self.fleet.cfg.fleet
        self._session = zenoh.open(self.conf)
        s = self._session
        self._pubs = [
            [
                s.declare_publisher(
                    estimates_key(name, l, k, self.slices),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE,
                )
                for k in range(self.slices)
            ]
            for l in range(self.fleet.n_filters)
        ]
        self._descriptors = {
            descriptor_key(name, d.filter_id): d.model_dump_json() for d in self.fleet.descriptors()
        }
        self._entities = [
            s.declare_queryable(f"fleet/{name}/filters/*/descriptor", self._on_descriptor_query),
            s.declare_queryable(faults_key(name), self._on_fault_query),
            s.declare_subscriber(faults_key(name), self._on_fault_put),
        ]
        return self

    def __exit__(self, *exc: object) -> None:
        for e in self._entities + [p for pubs in self._pubs for p in pubs]:
            e.undeclare()
        self._entities, self._pubs = [], []
        if self._session is not None:
            self._session.close()
            self._session = None

    # ---------------------------------------------------------------- faults, descriptors
    def apply(self, cmd: FaultCommand) -> FaultAck:
        with self.lock:
            ack = self.fleet.inject(cmd)
        self.acks.append(ack)
        log.info("fault command: %s", ack.message)
        return ack

    def _on_fault_query(self, query: Any) -> None:
        payload = query.payload
        if self.faults_refused is not None:
            ack = FaultAck(accepted=False, message=f"fault commands refused: {self.faults_refused}")
            log.warning("%s", ack.message)
            query.reply(query.key_expr, ack.model_dump_json())
            return
        try:
            if payload is None:
                raise ValueError("a fault query needs a FaultCommand as JSON payload")
            ack = self.apply(FaultCommand.model_validate_json(payload.to_bytes()))
        except (ValidationError, ValueError) as exc:
            ack = FaultAck(accepted=False, message=f"invalid fault command: {exc}")
        query.reply(query.key_expr, ack.model_dump_json())

    def _on_fault_put(self, sample: Any) -> None:
        if self.faults_refused is not None:
            log.warning("fault command refused: %s", self.faults_refused)
            return
        try:
            self.apply(FaultCommand.model_validate_json(sample.payload.to_bytes()))
        except ValidationError as exc:
            log.warning("ignoring invalid fault command: %s", exc)

    def _on_descriptor_query(self, query: Any) -> None:
        import zenoh

        for key, body in self._descriptors.items():
            if zenoh.KeyExpr(key).intersects(query.key_expr):
                query.reply(key, body)

    def publish_descriptors(self) -> None:
        import zenoh

        for key, body in self._descriptors.items():
            self._session.put(key, body, congestion_control=zenoh.CongestionControl.BLOCK)

    # ---------------------------------------------------------------- the loop
    def wait_for_subscribers(self, timeout: float) -> bool:
        """Wait until every estimate publisher has a matching subscriber (or timeout [s])."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if all(p.matching_status.matching for pubs in self._pubs for p in pubs):
                return True
            time.sleep(0.05)
        return False

    def run(self, steps: int, *, speed: float = 1.0, stop: threading.Event | None = None) -> int:
        """Simulate ``steps`` steps at ``speed`` x real time (0 = as fast as possible)."""
        cfg = self.fleet.cfg
        self.publish_descriptors()
        t0 = time.monotonic()
        done = 0
        for i in range(steps):
            if stop is not None and stop.is_set():
                break
            with self.lock:
                r = self.fleet.step()
            for est in r.estimates:
                pubs = self._pubs[est.filter_id]
                for part in split_slices(est, self.slices):  # empty slices too: complete
                    pubs[part.slice_index].put(encode_estimates(part, self.source))
            if self.publish_truth and not isinstance(r, ReplayStep):
                for s_id in range(self.fleet.n_vessels):
                    truth = ShipTruth(
                        fleet=cfg.fleet,
                        ship_id=s_id,
                        step=r.step,
                        time=r.time,
                        eta=tuple(r.eta[s_id]),
                        nu=tuple(r.nu[s_id]),
                        eta_ref=tuple(r.eta_ref[s_id]),
                    )
                    self._session.put(truth_key(cfg.fleet, s_id), truth.model_dump_json())
            if (i + 1) % self.descriptor_every == 0:
                self.publish_descriptors()
            done += 1
            if speed > 0:
                lag = t0 + (i + 1) * cfg.ts / speed - time.monotonic()
                if lag > 0:
                    time.sleep(lag)
        return done
