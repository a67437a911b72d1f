"""Estimate batches: their JSON form, their arrays, and the compact binary encoding of the hot
path (:func:`encode_estimates` / :func:`decode_estimates`)."""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, field_validator

from .base import SCHEMA_VERSION, _Message, check_fleet_name

__all__ = [
    "ShipEstimate",
    "EstimateBatch",
    "EstimateArrays",
    "DecodeError",
    "MAX_SHIPS_PER_BATCH",
    "encode_estimates",
    "decode_estimates",
]


# ---------------------------------------------------------------- estimates
class ShipEstimate(BaseModel):
    """One ship's entry in an estimate batch (JSON form; the wire uses the binary form)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    ship_id: int = Field(ge=0, lt=2**62)
    track_age: int = Field(ge=0, description="Steps since the filter started this track")
    y_pred: tuple[float, float, float] = Field(description="C x(k|k-1): x [m], y [m], psi [rad]")
    innovation: tuple[float, float, float] = Field(description="z(k) - y_pred [m, m, rad]")
    innovation_cov: list[list[float]] = Field(description="S(k), 3x3 [m^2, rad^2]")
    u: tuple[float, float, float] = Field(description="Earth-frame input tau* [N, N, N m]")
    z: tuple[float, float, float] = Field(description="Measurement [m, m, rad]")


class EstimateBatch(_Message):
    """One local filter's output for one step, batched over the ships it tracks."""

    fleet: str
    filter_id: int = Field(ge=0, lt=2**31)
    step: int = Field(ge=0)
    time: float = Field(description="Simulated time of the step [s]")
    ships: list[ShipEstimate]

    @field_validator("fleet")
    @classmethod
    def _fleet(cls, v: str) -> str:
        return check_fleet_name(v)


@dataclass(frozen=True, slots=True)
class EstimateArrays:
    """The array form of an :class:`EstimateBatch` (what the monitor works on).

    Shapes: ``n`` ships; ``ship_ids (n,)``, ``track_age (n,)``, ``y_pred, innovation, u, z (n, 3)``,
    ``innovation_cov (n, 3, 3)``.
    """

    fleet: str
    filter_id: int
    step: int
    time: float
    ship_ids: npt.NDArray[np.int64]
    track_age: npt.NDArray[np.int64]
    y_pred: npt.NDArray[np.float64]
    innovation: npt.NDArray[np.float64]
    innovation_cov: npt.NDArray[np.float64]
    u: npt.NDArray[np.float64]
    z: npt.NDArray[np.float64]

    def to_model(self) -> EstimateBatch:
        ships = [
            ShipEstimate(
                ship_id=int(self.ship_ids[i]),
                track_age=int(self.track_age[i]),
                y_pred=tuple(self.y_pred[i]),
                innovation=tuple(self.innovation[i]),
                innovation_cov=self.innovation_cov[i].tolist(),
                u=tuple(self.u[i]),
                z=tuple(self.z[i]),
            )
            for i in range(self.ship_ids.size)
        ]
        return EstimateBatch(
            fleet=self.fleet, filter_id=self.filter_id, step=self.step, time=self.time, ships=ships
        )

    @classmethod
    def from_model(cls, m: EstimateBatch) -> EstimateArrays:
        n = len(m.ships)

        def col(name: str) -> npt.NDArray[np.float64]:
            return np.array([getattr(s, name) for s in m.ships], dtype=float).reshape(n, 3)

        return cls(
            fleet=m.fleet,
            filter_id=m.filter_id,
            step=m.step,
            time=m.time,
            ship_ids=np.array([s.ship_id for s in m.ships], dtype=np.int64),
            track_age=np.array([s.track_age for s in m.ships], dtype=np.int64),
            y_pred=col("y_pred"),
            innovation=col("innovation"),
            innovation_cov=np.array([s.innovation_cov for s in m.ships], float).reshape(n, 3, 3),
            u=col("u"),
            z=col("z"),
        )


class DecodeError(ValueError):
    """A malformed estimate payload; ``reason`` is a short key used in the drop counters."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason


_MAGIC = b"FDIE"
_HEAD = struct.Struct("<4sHHIqdIH")  # magic, version, flags, filter, step, time, n, fleet len
_TRIU = np.triu_indices(3)
_FLOATS_PER_SHIP = 3 + 3 + 6 + 3 + 3
MAX_SHIPS_PER_BATCH = 100_000


def encode_estimates(b: EstimateArrays) -> bytes:
    """Binary form of an estimate batch: a fixed header, then int64 ids/ages and float64 rows.

    Layout (little-endian): ``<4sHHIqdIH`` header (magic ``FDIE``, schema version, flags,
    filter id, step, time [s], n ships, fleet-name length), the UTF-8 fleet name, ``int64[n]``
    ship ids, ``int64[n]`` track ages, then ``float64[n, 18]`` rows of y_pred (3), innovation (3),
    the upper triangle of S (xx, xy, xpsi, yy, ypsi, psipsi), u (3) and z (3).
    """
    fleet = b.fleet.encode()
    n = int(b.ship_ids.size)
    rows = np.concatenate(
        [
            b.y_pred.reshape(n, 3),
            b.innovation.reshape(n, 3),
            b.innovation_cov.reshape(n, 3, 3)[:, _TRIU[0], _TRIU[1]],
            b.u.reshape(n, 3),
            b.z.reshape(n, 3),
        ],
        axis=1,
    )
    head = _HEAD.pack(_MAGIC, SCHEMA_VERSION, 0, b.filter_id, b.step, b.time, n, len(fleet))
    return b"".join(
        [
            head,
            fleet,
            np.ascontiguousarray(b.ship_ids, dtype="<i8").tobytes(),
            np.ascontiguousarray(b.track_age, dtype="<i8").tobytes(),
            np.ascontiguousarray(rows, dtype="<f8").tobytes(),
        ]
    )


def decode_estimates(payload: bytes) -> EstimateArrays:
    """Parse and validate a binary estimate batch.

    Raises
    ------
    DecodeError
        With ``reason`` one of ``truncated``, ``bad_magic``, ``bad_version``, ``too_large``,
        ``bad_length``, ``bad_fleet``, ``bad_ids``, ``non_finite``, ``bad_covariance``.
    """
    if len(payload) < _HEAD.size:
        raise DecodeError("truncated", f"{len(payload)} bytes is shorter than the header")
    magic, version, _flags, filter_id, step, time, n, flen = _HEAD.unpack_from(payload)
    if magic != _MAGIC:
        raise DecodeError("bad_magic", f"magic {magic!r} is not {_MAGIC!r}")
    if version != SCHEMA_VERSION:
        raise DecodeError("bad_version", f"schema version {version}, expected {SCHEMA_VERSION}")
    if n > MAX_SHIPS_PER_BATCH:
        raise DecodeError("too_large", f"{n} ships in one batch (max {MAX_SHIPS_PER_BATCH})")
    expected = _HEAD.size + flen + 16 * n + 8 * _FLOATS_PER_SHIP * n
    if len(payload) != expected:
        raise DecodeError("bad_length", f"{len(payload)} bytes, header implies {expected}")
    off = _HEAD.size
    try:
        fleet = check_fleet_name(payload[off : off + flen].decode())
    except (UnicodeDecodeError, ValueError) as exc:
        raise DecodeError("bad_fleet", str(exc)) from None
    off += flen
    ids = np.frombuffer(payload, "<i8", n, off).astype(np.int64)
    off += 8 * n
    age = np.frombuffer(payload, "<i8", n, off).astype(np.int64)
    off += 8 * n
    rows = np.frombuffer(payload, "<f8", n * _FLOATS_PER_SHIP, off).reshape(n, _FLOATS_PER_SHIP)
    if step < 0 or (n and (ids.min() < 0 or age.min() < 0)):
        raise DecodeError("bad_ids", "negative step, ship id or track age")
    # publishers send ids in order; only an unordered batch needs the sort
    if n > 1 and not bool(np.all(ids[1:] > ids[:-1])) and np.unique(ids).size != n:
        raise DecodeError("bad_ids", "duplicate ship id in one batch")
    if not (np.isfinite(rows).all() and np.isfinite(time)):
        raise DecodeError("non_finite", "NaN or inf in the batch")
    cov = np.empty((n, 3, 3))
    cov[:, _TRIU[0], _TRIU[1]] = rows[:, 6:12]
    cov[:, _TRIU[1], _TRIU[0]] = rows[:, 6:12]
    if n:
        # Sylvester's criterion on the 3x3 stacks: leading minors all positive.
        a, b, c, d, e, f = (rows[:, 6 + i] for i in range(6))  # upper triangle, row-wise
        m1 = a
        m2 = a * d - b * b
        m3 = a * (d * f - e * e) - b * (b * f - e * c) + c * (b * e - d * c)
        if not ((m1 > 0).all() and (m2 > 0).all() and (m3 > 0).all()):
            raise DecodeError("bad_covariance", "innovation covariance not positive definite")
    return EstimateArrays(
        fleet=fleet,
        filter_id=int(filter_id),
        step=int(step),
        time=float(time),
        ship_ids=ids,
        track_age=age,
        y_pred=rows[:, 0:3].copy(),
        innovation=rows[:, 3:6].copy(),
        innovation_cov=cov,
        u=rows[:, 12:15].copy(),
        z=rows[:, 15:18].copy(),
    )
