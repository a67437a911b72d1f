"""Versions, names and the Zenoh key space of the contract; the base of its messages."""

from __future__ import annotations

import math
import re
from typing import Literal

from pydantic import BaseModel, ConfigDict, field_validator

__all__ = [
    "SCHEMA_VERSION",
    "PHYSICAL_PARAMETERS",
    "ParameterName",
    "FilterStatus",
    "parse_change",
    "check_fleet_name",
    "descriptor_key",
    "estimates_key",
    "truth_key",
    "faults_key",
    "alarms_key",
    "health_key",
    "liveliness_key",
]

SCHEMA_VERSION = 1

PHYSICAL_PARAMETERS: tuple[str, ...] = (
    "m11",
    "m22",
    "m23",
    "m33",
    "d11",
    "d22",
    "d23",
    "d32",
    "d33",
)
ParameterName = Literal["m11", "m22", "m23", "m33", "d11", "d22", "d23", "d32", "d33"]
FilterStatus = Literal["calibrating", "healthy", "faulty"]

_NAME_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def parse_change(text: str) -> float:
    """'0.5%' -> 0.005, '-1%' -> -0.01, '0.002' -> 0.002."""
    t = text.strip()
    value = float(t[:-1]) / 100.0 if t.endswith("%") else float(t)
    if not math.isfinite(value) or abs(value) >= 0.5:
        raise ValueError(f"change {text!r} must be a finite relative change below 50 %")
    return value


def check_fleet_name(name: str) -> str:
    """Return ``name`` if it is a valid fleet id (letters, digits, ``_``, ``-``; 1-64 chars)."""
    if not _NAME_RE.match(name):
        raise ValueError(f"fleet name {name!r} must match {_NAME_RE.pattern}")
    return name


# ---------------------------------------------------------------- key space
def descriptor_key(fleet: str, filter_id: int | str) -> str:
    return f"fleet/{fleet}/filters/{filter_id}/descriptor"


def estimates_key(fleet: str, filter_id: int | str) -> str:
    return f"fleet/{fleet}/filters/{filter_id}/estimates"


def truth_key(fleet: str, ship: int | str) -> str:
    return f"fleet/{fleet}/ships/{ship}/truth"


def faults_key(fleet: str) -> str:
    return f"fleet/{fleet}/control/faults"


def alarms_key(fleet: str, filter_id: int | str) -> str:
    return f"fdi/{fleet}/alarms/{filter_id}"


def health_key(fleet: str, filter_id: int | str) -> str:
    return f"fdi/{fleet}/health/{filter_id}"


def liveliness_key(instance: str) -> str:
    """Liveliness token of one running service instance."""
    return f"fdi/services/{instance}"


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    schema_version: int = SCHEMA_VERSION

    @field_validator("schema_version")
    @classmethod
    def _known_version(cls, v: int) -> int:
        if v != SCHEMA_VERSION:
            raise ValueError(f"unsupported schema_version {v} (this reader knows {SCHEMA_VERSION})")
        return v
