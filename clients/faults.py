"""Sending fault-injection commands to the simulator over Zenoh."""

from __future__ import annotations

from typing import Any

from fdi_service.schema import FaultAck, FaultCommand, faults_key


class NoSimulator(RuntimeError):
    """No simulator answered the fault query."""


def inject(session: Any, cmd: FaultCommand, *, timeout: float = 5.0) -> FaultAck:
    """Query ``fleet/{fleet}/control/faults`` with ``cmd``; return the simulator's ack.

    Raises
    ------
    NoSimulator
        If no queryable answered within ``timeout`` [s].
    """
    for reply in session.get(faults_key(cmd.fleet), payload=cmd.model_dump_json(),
                             timeout=timeout):  # fmt: skip
        if reply.ok is not None:
            return FaultAck.model_validate_json(reply.ok.payload.to_bytes())
    raise NoSimulator(f"no simulator answered on {faults_key(cmd.fleet)} within {timeout} s")
