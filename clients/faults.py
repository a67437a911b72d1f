"""Sending fault-injection commands to the simulator over Zenoh."""

from __future__ import annotations

import time
from typing import Any

from fdi_service.schema import FaultAck, FaultCommand, faults_key, parse_change


class NoSimulator(RuntimeError):
    """No simulator answered the fault query."""


def inject(session: Any, cmd: FaultCommand, *, timeout: float = 5.0) -> FaultAck:
    """Query ``fleet/{fleet}/control/faults`` with ``cmd``; return the simulator's ack.

    A session that has just opened may not yet have discovered the simulator's queryable
    (peers find each other by gossip through the service), so the query waits until a
    queryable matches, within the same ``timeout`` [s].

    Raises
    ------
    NoSimulator
        If no queryable answered within ``timeout``.
    """
    key = faults_key(cmd.fleet)
    deadline = time.monotonic() + timeout
    querier = session.declare_querier(key, timeout=timeout)
    try:
        while not querier.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.02)
        for reply in querier.get(payload=cmd.model_dump_json()):
            if reply.ok is not None:
                return FaultAck.model_validate_json(reply.ok.payload.to_bytes())
    finally:
        querier.undeclare()
    raise NoSimulator(f"no simulator answered on {key} within {timeout} s")


def fault_command(
    fleet: str,
    filter_id: int,
    param: str,
    change: str,
    at: float | None = None,
    end: float | None = None,
) -> FaultCommand:
    """The command that changes ``param`` of ``filter_id``'s model by ``change`` ("0.5%" or
    "0.005") from simulated time ``at`` [s] (default now) until ``end`` [s]; ValueError for a
    change that is not a finite relative change below 50 %."""
    return FaultCommand(
        fleet=fleet,
        filter_id=filter_id,
        param=param,
        change=parse_change(change),
        at=at,
        end=end,
    )
