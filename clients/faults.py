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
    filter_id: int | None,
    param: str | None,
    change: str,
    at: float | None = None,
    end: float | None = None,
    *,
    kind: str = "param",
    sensor_id: int | None = None,
) -> FaultCommand:
    """The command of a fault from simulated time ``at`` [s] (default now) until ``end`` [s]:
    with kind "param", ``param`` of ``filter_id``'s model by a relative ``change`` ("0.5%" or
    "0.005"); with q_scale or r_scale, its Q or R by a factor ("10", "x10", "0.25"); with a
    sensor kind, ``sensor_id``'s fault of size ``change`` in the kind's unit (FAULT_KINDS).
    ValueError (pydantic's, a ValueError) for a change the kind does not allow."""
    if kind == "param":
        value = parse_change(change)
    else:
        text = change.strip()
        try:
            value = float(text[1:] if text.lower().startswith("x") else text)
        except ValueError:
            raise ValueError(f"change {change!r} is not a number") from None
    return FaultCommand.model_validate(
        {
            "fleet": fleet,
            "kind": kind,
            "filter_id": filter_id,
            "sensor_id": sensor_id,
            "param": param,
            "change": value,
            "at": at,
            "end": end,
        }
    )
