"""Versions, names and the Zenoh key space of the contract; the base of its messages."""

from __future__ import annotations

import math
import re
import secrets
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, field_validator

__all__ = [
    "SCHEMA_VERSION",
    "ACCEPTED_VERSIONS",
    "MAX_SLICES",
    "ship_slice",
    "alarm_id",
    "OUTPUT_NAMES",
    "KindSpec",
    "KIND_SPECS",
    "PHYSICAL_PARAMETERS",
    "ParameterName",
    "FilterStatus",
    "parse_change",
    "check_fleet_name",
    "check_slice_count",
    "descriptor_key",
    "estimates_key",
    "parse_estimates_key",
    "truth_key",
    "faults_key",
    "alarms_key",
    "health_key",
    "liveliness_key",
    "ingest_key",
    "new_source_id",
]

#: the version this code writes: 2 added the kinematic and linear model kinds, declared
#: outputs and inputs, the per-ship measured flag and the grid's geodetic reference; 3 added
#: the publisher's source id to estimate batches (a second publisher on one fleet is told
#: apart) and the fleet notices on ``fdi/{fleet}/alarms/notice``; 4 added the ship slice of
#: an estimate batch (slice s of S, by :func:`ship_slice`) and its key
#: ``fleet/{fleet}/filters/{filter}/estimates/{S}/{s}``, so that a shard subscribes to its
#: ships only
SCHEMA_VERSION = 4
#: the versions it reads (a version-1 message is a ship3dof/usv filter measuring x, y, psi
#: with a 3-vector input every step; a version-1 or -2 batch has source 0, "not said"; a
#: version-1 to -3 batch is whole: slice 0 of 1)
ACCEPTED_VERSIONS: tuple[int, ...] = (1, 2, 3, 4)
#: the most slices a publisher may cut a filter's batches into (a slice count is a shard count)
MAX_SLICES = 256


def new_source_id() -> int:
    """A publisher's source id for its estimate batches: random, never 0 (0: not said)."""
    return secrets.randbelow(2**63 - 1) + 1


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
#: unmonitored: the filter could not be calibrated (too little or unidentifiable traffic);
#: no test runs on it, and its reason is in /calibration and /fleets
FilterStatus = Literal["calibrating", "healthy", "faulty", "unmonitored"]

#: the output channels a filter may declare; the monitor keeps them in three slots: x, y and
#: the heading-like angle (psi, the heading, or course, the course over ground) [m, m, rad]
OUTPUT_NAMES: tuple[str, ...] = ("x", "y", "psi", "course")


@dataclass(frozen=True)
class KindSpec:
    """What the contract knows of a model kind: its parameters and dimensions.

    ``state_dim`` is the size of Q (None: from the descriptor's own F, kind ``linear``);
    ``outputs`` and ``inputs`` the defaults of a descriptor that declares none.
    """

    parameters: tuple[str, ...]
    state_dim: int | None
    outputs: tuple[str, ...]
    inputs: tuple[str, ...]


KIND_SPECS: dict[str, KindSpec] = {
    "ship3dof": KindSpec(PHYSICAL_PARAMETERS, 6, ("x", "y", "psi"), ("fx", "fy", "mz")),
    "usv": KindSpec(PHYSICAL_PARAMETERS, 6, ("x", "y", "psi"), ("tau_u", "tau_v", "tau_r")),
    # white-acceleration intensity q [m^2/s^3] of each plane axis; state x, y, vx, vy
    "cv": KindSpec(("accel_psd",), 4, ("x", "y"), ()),
    # plus the turn-rate intensity [rad^2/s^3]; state x, y, speed, course, turn rate
    "ct": KindSpec(("accel_psd", "turn_psd"), 5, ("x", "y"), ()),
    "linear": KindSpec((), None, ("x", "y"), ()),
}

_NAME_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def parse_change(text: str) -> float:
    """'0.5%' -> 0.005, '-1%' -> -0.01, '0.002' -> 0.002."""
    t = text.strip()
    value = float(t[:-1]) / 100.0 if t.endswith("%") else float(t)
    if not math.isfinite(value) or abs(value) >= 0.5:
        raise ValueError(f"change {text!r} must be a finite relative change below 50 %")
    return value


def check_slice_count(count: int) -> int:
    """Return ``count`` if a publisher may cut its batches in that many slices (1 to
    MAX_SLICES); ValueError otherwise."""
    if not 1 <= count <= MAX_SLICES:
        raise ValueError(f"{count} slices: 1 to {MAX_SLICES}")
    return count


def check_fleet_name(name: str) -> str:
    """Return ``name`` if it is a valid fleet id (letters, digits, ``_``, ``-``; 1-64 chars)."""
    if not _NAME_RE.match(name):
        raise ValueError(f"fleet name {name!r} must match {_NAME_RE.pattern}")
    return name


# ---------------------------------------------------------------- key space
def descriptor_key(fleet: str, filter_id: int | str) -> str:
    return f"fleet/{fleet}/filters/{filter_id}/descriptor"


def estimates_key(
    fleet: str, filter_id: int | str, slice_index: int | str = 0, slice_count: int | str = 1
) -> str:
    """The key of a filter's estimate batches; of slice ``slice_index`` of ``slice_count``
    (:func:`ship_slice`) when the publisher cuts them (``.../estimates/{S}/{s}``, version 4);
    ``slice_index="*"`` and a count: the key expression of every slice of that count."""
    key = f"fleet/{fleet}/filters/{filter_id}/estimates"
    return key if slice_count == 1 else f"{key}/{slice_count}/{slice_index}"


def parse_estimates_key(key: str) -> tuple[str, int, int, int] | None:
    """:func:`estimates_key`'s fleet, filter id, slice index and slice count back from the
    key; None if ``key`` is not an estimate batch's."""
    parts = key.split("/")
    if len(parts) not in (5, 7) or parts[0] != "fleet" or parts[2] != "filters":
        return None
    if parts[4] != "estimates" or not all(p.isdigit() for p in parts[3:4] + parts[5:]):
        return None
    count, index = (int(parts[5]), int(parts[6])) if len(parts) == 7 else (1, 0)
    return parts[1], int(parts[3]), index, count


_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def ship_slice(ship_ids: npt.NDArray[np.integer[Any]], n: int) -> npt.NDArray[np.int64]:
    """The slice (0 .. n-1) of each ship id: the splitmix64 finaliser of the id, modulo n.

    A publisher that cuts its batches in n slices puts each ship in this slice, and shard
    K of n (``fdi-service --shard K/n``) takes the ships of slice K, so the two agree
    without talking. Stable across processes, hosts and versions (no Python ``hash``
    salt), and even over ids that share their last digits (MMSI blocks of one flag state
    or operator).
    """
    x = np.asarray(ship_ids).astype(np.uint64)
    x = (x ^ (x >> np.uint64(30))) * _M1
    x = (x ^ (x >> np.uint64(27))) * _M2
    x ^= x >> np.uint64(31)
    return (x % np.uint64(n)).astype(np.int64)


def truth_key(fleet: str, ship: int | str) -> str:
    return f"fleet/{fleet}/ships/{ship}/truth"


def faults_key(fleet: str) -> str:
    return f"fleet/{fleet}/control/faults"


def alarm_id(fleet: str, window_index: int, filter_id: int) -> str:
    """The stable id of the alarm of ``filter_id`` (-1: unisolated) in window ``window_index``."""
    return f"{fleet}:{window_index}:{'unisolated' if filter_id < 0 else filter_id}"


def alarms_key(fleet: str, filter_id: int | str) -> str:
    return f"fdi/{fleet}/alarms/{filter_id}"


def health_key(fleet: str, filter_id: int | str) -> str:
    return f"fdi/{fleet}/health/{filter_id}"


def ingest_key(instance: str) -> str:
    """Queryable of one service instance's ingest queue: ``{"queue_depth": n,
    "queue_capacity": m}`` (JSON); publishers pace themselves on it."""
    return f"fdi/services/{instance}/ingest"


def liveliness_key(instance: str) -> str:
    """Liveliness token of one running service instance."""
    return f"fdi/services/{instance}"


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    schema_version: int = SCHEMA_VERSION

    @field_validator("schema_version")
    @classmethod
    def _known_version(cls, v: int) -> int:
        if v not in ACCEPTED_VERSIONS:
            raise ValueError(
                f"unsupported schema_version {v} (this reader knows {list(ACCEPTED_VERSIONS)})"
            )
        return v
