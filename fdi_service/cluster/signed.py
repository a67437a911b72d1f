"""The calibration an aggregator hands its shards and its standby, signed.

A calibration is the monitor's saved state (:mod:`fdi_service.monitor.state`, a pickle of
the core's models), so it must never be read from whoever can put on the key: it carries an
HMAC-SHA256 over everything after it, with the key of ``--cluster-key-file`` that every
process of one deployment shares, and is unpickled only once the tag checks out.

Layout: ``FDIC``, the 32-byte tag, ``<I`` length of the JSON header (fleet, first block,
block length in steps, the monitor's options, the sender), the header, the state.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["CalibrationMessage", "SignatureError", "read_key", "sign", "verify"]

_MAGIC = b"FDIC"
_LEN = struct.Struct("<I")
_TAG = 32
#: least key length [bytes]
MIN_KEY = 16


class SignatureError(ValueError):
    """A calibration message that is malformed or not signed with this deployment's key."""


@dataclass(frozen=True)
class CalibrationMessage:
    """What a shard needs to monitor its ships as the aggregator calibrated them.

    ``first_block``: the first block the shards give sums of; ``block_steps``: steps per
    block; ``config``: the monitor's options (MonitorConfig.as_dict), which the shard takes,
    so that the state's calibration options match; ``state``: FleetMonitor.export_state.
    """

    fleet: str
    first_block: int
    block_steps: int
    config: dict[str, Any]
    state: bytes
    sender: str = ""


def read_key(path: Path) -> bytes:
    """The shared key in ``path`` (its bytes, stripped); ValueError if missing or short."""
    try:
        key = path.read_bytes().strip()
    except OSError as exc:
        raise ValueError(f"--cluster-key-file {str(path)!r}: {exc.strerror}") from None
    if len(key) < MIN_KEY:
        raise ValueError(
            f"--cluster-key-file {str(path)!r} holds {len(key)} bytes: at least {MIN_KEY} "
            "are needed (e.g. python -c 'import secrets; print(secrets.token_urlsafe(32))')"
        )
    return key


def sign(key: bytes, m: CalibrationMessage) -> bytes:
    """The signed wire form of ``m``."""
    head = json.dumps(
        {
            "fleet": m.fleet,
            "first_block": m.first_block,
            "block_steps": m.block_steps,
            "config": m.config,
            "sender": m.sender,
        }
    ).encode()
    body = _LEN.pack(len(head)) + head + m.state
    return _MAGIC + hmac.new(key, body, hashlib.sha256).digest() + body


def verify(key: bytes, payload: bytes) -> CalibrationMessage:
    """The message, once its tag checks out; SignatureError otherwise."""
    if len(payload) < len(_MAGIC) + _TAG + _LEN.size or not payload.startswith(_MAGIC):
        raise SignatureError("not a calibration message")
    tag, body = payload[4 : 4 + _TAG], payload[4 + _TAG :]
    if not hmac.compare_digest(tag, hmac.new(key, body, hashlib.sha256).digest()):
        raise SignatureError("bad signature: signed with another --cluster-key-file, or altered")
    (n,) = _LEN.unpack_from(body)
    try:
        head = json.loads(body[_LEN.size : _LEN.size + n])
        return CalibrationMessage(
            fleet=str(head["fleet"]),
            first_block=int(head["first_block"]),
            block_steps=int(head["block_steps"]),
            config=dict(head["config"]),
            state=body[_LEN.size + n :],
            sender=str(head.get("sender", "")),
        )
    except (ValueError, KeyError, TypeError) as exc:
        raise SignatureError(f"malformed header: {exc}") from None
