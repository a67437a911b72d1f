"""Estimate batches: their JSON form, their arrays, and the compact binary encoding of the hot
path (:func:`encode_estimates` / :func:`decode_estimates`)."""

from __future__ import annotations

import dataclasses
import functools
import struct
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, field_validator

from .base import (
    ACCEPTED_VERSIONS,
    MAX_SLICES,
    SCHEMA_VERSION,
    _Message,
    check_fleet_name,
    check_slice_count,
    ship_slice,
)

__all__ = [
    "ShipEstimate",
    "EstimateBatch",
    "EstimateArrays",
    "DecodeError",
    "MAX_SHIPS_PER_BATCH",
    "encode_estimates",
    "decode_estimates",
    "split_slices",
    "merge_slices",
]


# ---------------------------------------------------------------- estimates
class ShipEstimate(BaseModel):
    """One ship's entry in an estimate batch (JSON form; the wire uses the binary form)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    ship_id: int = Field(ge=0, lt=2**62)
    track_age: int = Field(ge=0, description="Steps since the filter started this track")
    measured: bool = Field(
        True,
        description="Whether a report updated the track this cycle; a predict-only cycle "
        "carries a zero innovation and z = y_pred",
    )
    y_pred: list[float] = Field(description="C x(k|k-1), the declared outputs [m, m, rad]")
    innovation: list[float] = Field(description="z(k) - y_pred [m, m, rad]")
    innovation_cov: list[list[float]] = Field(description="S(k), outputs x outputs [m^2, rad^2]")
    u: list[float] = Field(description="The declared inputs (none: [])")
    z: list[float] = Field(description="Measurement, the declared outputs [m, m, rad]")


class EstimateBatch(_Message):
    """One local filter's output for one step, batched over the ships it tracks."""

    fleet: str
    filter_id: int = Field(ge=0, lt=2**31)
    step: int = Field(ge=0)
    time: float = Field(description="Simulated time of the step [s]")
    ships: list[ShipEstimate]
    source: int = Field(
        0,
        ge=0,
        lt=2**64,
        description="The publisher's id, random per process (0: not said); batches of a "
        "second source on the fleet are dropped as other_source",
    )

    @field_validator("fleet")
    @classmethod
    def _fleet(cls, v: str) -> str:
        return check_fleet_name(v)


@dataclass(frozen=True, slots=True)
class EstimateArrays:
    """The array form of an :class:`EstimateBatch` (what the monitor works on).

    Shapes: ``n`` ships, ``c`` declared outputs, ``q`` declared inputs; ``ship_ids (n,)``,
    ``track_age (n,)``, ``measured (n,)`` bool, ``y_pred, innovation, z (n, c)``,
    ``innovation_cov (n, c, c)``, ``u (n, q)`` (version-1 batches: c = q = 3, all measured).
    ``source`` is the publisher's id (0: not said, as in version-1 and -2 batches).
    ``slice_index`` of ``slice_count``: which ships of the filter's step the batch holds,
    those whose :func:`~fdi_service.schema.base.ship_slice` is ``slice_index`` (version 4;
    0 of 1, every ship, before).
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
    measured: npt.NDArray[np.bool_] | None = None
    source: int = 0
    slice_index: int = 0
    slice_count: int = 1

    @property
    def n_outputs(self) -> int:
        return int(self.y_pred.shape[1]) if self.y_pred.ndim == 2 else 3

    @property
    def n_inputs(self) -> int:
        return int(self.u.shape[1]) if self.u.ndim == 2 else 3

    @property
    def measured_mask(self) -> npt.NDArray[np.bool_]:
        """Which ships a report updated this cycle (all of them if not said)."""
        if self.measured is None:
            return np.ones(self.ship_ids.size, bool)
        return self.measured

    def to_model(self) -> EstimateBatch:
        meas = self.measured_mask
        ships = [
            ShipEstimate(
                ship_id=int(self.ship_ids[i]),
                track_age=int(self.track_age[i]),
                measured=bool(meas[i]),
                y_pred=self.y_pred[i].tolist(),
                innovation=self.innovation[i].tolist(),
                innovation_cov=self.innovation_cov[i].tolist(),
                u=self.u[i].tolist(),
                z=self.z[i].tolist(),
            )
            for i in range(self.ship_ids.size)
        ]
        return EstimateBatch(
            fleet=self.fleet,
            filter_id=self.filter_id,
            step=self.step,
            time=self.time,
            ships=ships,
            source=self.source,
        )

    @classmethod
    def from_model(cls, m: EstimateBatch) -> EstimateArrays:
        n = len(m.ships)
        c = len(m.ships[0].y_pred) if n else 3
        q = len(m.ships[0].u) if n else 3
        for s in m.ships:
            if (len(s.y_pred), len(s.innovation), len(s.z), len(s.u)) != (c, c, c, q) or (
                np.shape(s.innovation_cov) != (c, c)
            ):
                raise ValueError(f"ship {s.ship_id}: channels differ from the batch's first ship")

        def col(name: str, width: int) -> npt.NDArray[np.float64]:
            return np.array([getattr(s, name) for s in m.ships], dtype=float).reshape(n, width)

        return cls(
            fleet=m.fleet,
            filter_id=m.filter_id,
            step=m.step,
            time=m.time,
            ship_ids=np.array([s.ship_id for s in m.ships], dtype=np.int64),
            track_age=np.array([s.track_age for s in m.ships], dtype=np.int64),
            y_pred=col("y_pred", c),
            innovation=col("innovation", c),
            innovation_cov=np.array([s.innovation_cov for s in m.ships], float).reshape(n, c, c),
            u=col("u", q),
            z=col("z", c),
            measured=np.array([s.measured for s in m.ships], bool),
            source=m.source,
        )


class DecodeError(ValueError):
    """A malformed estimate payload; ``reason`` is a short key used in the drop counters."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason


_MAGIC = b"FDIE"
_HEAD = struct.Struct("<4sHHIqdIH")  # magic, version, flags, filter, step, time, n, fleet len
_DIMS = struct.Struct("<BB")  # version 2: outputs c, inputs q
_SOURCE = struct.Struct("<Q")  # version 3: the publisher's source id
_SLICE = struct.Struct("<HH")  # version 4: slice index s, slice count S
MAX_SHIPS_PER_BATCH = 100_000


def _floats_per_ship(c: int, q: int) -> int:
    return 3 * c + c * (c + 1) // 2 + q


def encode_estimates(b: EstimateArrays, source: int | None = None) -> bytes:
    """Binary form (schema version 4, SCHEMA_VERSION) of an estimate batch.

    Layout (little-endian): ``<4sHHIqdIH`` header (magic ``FDIE``, schema version, flags,
    filter id, step, time [s], n ships, fleet-name length), ``<BB`` (c outputs, q inputs),
    ``<Q`` the publisher's source id, ``<HH`` the slice s of S (version 4), the UTF-8
    fleet name, ``int64[n]`` ship ids,
    ``int64[n]`` track ages, ``uint8[n]`` measured flags, then
    ``float64[n, 3c + c(c+1)/2 + q]`` rows of y_pred (c), innovation (c), the upper triangle
    of S row-wise, u (q) and z (c). Read by :func:`decode_estimates` also: version 3 (no
    slice: the whole batch), version 2 (no source id either) and version 1 (c = q = 3, no
    dimension bytes, no flags, no source id).
    ``source`` (default: ``b.source``) is the publisher's id (:func:`new_source_id`).
    """
    fleet = b.fleet.encode()
    n = int(b.ship_ids.size)
    c, q = b.n_outputs, b.n_inputs
    triu = np.triu_indices(c)
    rows = np.concatenate(
        [
            b.y_pred.reshape(n, c),
            b.innovation.reshape(n, c),
            b.innovation_cov.reshape(n, c, c)[:, triu[0], triu[1]],
            b.u.reshape(n, q),
            b.z.reshape(n, c),
        ],
        axis=1,
    )
    head = _HEAD.pack(_MAGIC, SCHEMA_VERSION, 0, b.filter_id, b.step, b.time, n, len(fleet))
    return b"".join(
        [
            head,
            _DIMS.pack(c, q),
            _SOURCE.pack(b.source if source is None else source),
            _SLICE.pack(b.slice_index, b.slice_count),
            fleet,
            np.ascontiguousarray(b.ship_ids, dtype="<i8").tobytes(),
            np.ascontiguousarray(b.track_age, dtype="<i8").tobytes(),
            np.ascontiguousarray(b.measured_mask, dtype=np.uint8).tobytes(),
            np.ascontiguousarray(rows, dtype="<f8").tobytes(),
        ]
    )


def _cov_columns(c: int) -> npt.NDArray[np.intp]:
    """The row columns of a batch that make S (n, c, c) row-major: S[i, j] is the upper
    triangle's entry (min(i, j), max(i, j)), which follows the 2c columns of y_pred and e."""
    iu = {(int(i), int(j)): k for k, (i, j) in enumerate(zip(*np.triu_indices(c), strict=True))}
    return np.array([2 * c + iu[min(i, j), max(i, j)] for i in range(c) for j in range(c)], np.intp)


_COV_COLUMNS = {c: _cov_columns(c) for c in (1, 2, 3)}


@functools.lru_cache(maxsize=1024)
def _fleet_name(raw: bytes) -> str:
    """The batch's fleet name, checked (DecodeError ``bad_fleet``, not cached); a publisher
    sends the same one every batch, so the names seen are kept and a batch costs a look-up,
    not a decode and a regex."""
    try:
        return check_fleet_name(raw.decode())
    except (UnicodeDecodeError, ValueError) as exc:
        raise DecodeError("bad_fleet", str(exc)) from None


@functools.lru_cache(maxsize=1024)
def _in_slice(ids: bytes, index: int, count: int) -> bool:
    """Whether every int64 id of ``ids`` is in slice ``index`` of ``count`` (a publisher
    sends the same ids step after step: the answer is kept)."""
    return bool((ship_slice(np.frombuffer(ids, np.int64), count) == index).all())


def _positive_definite(cov: npt.NDArray[np.float64]) -> bool:
    """Whether every matrix of the (n, c, c) stack is positive definite (c <= 3: Sylvester's
    leading minors in closed form; larger: a Cholesky per stack)."""
    c = cov.shape[1]
    if c == 0:
        return True
    m1 = cov[:, 0, 0]
    if c == 1:
        return bool((m1 > 0).all())
    m2 = m1 * cov[:, 1, 1] - cov[:, 0, 1] ** 2
    if c == 2:
        return bool((m1 > 0).all() and (m2 > 0).all())
    if c == 3:
        a, b, e = cov[:, 0, 0], cov[:, 0, 1], cov[:, 0, 2]
        d, f, g = cov[:, 1, 1], cov[:, 1, 2], cov[:, 2, 2]
        m3 = a * (d * g - f * f) - b * (b * g - f * e) + e * (b * f - d * e)
        return bool(np.minimum(np.minimum(m1, m2), m3).min() > 0)  # NaN: False
    try:
        np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        return False
    return True


def _dims_and_source(
    payload: bytes, version: int, n: int
) -> tuple[int, int, int, int, tuple[int, int], int]:
    """What follows the header, by schema version: outputs c, inputs q, the bytes of the
    measured flags, the source id, the slice (s, S), and the offset after them
    (DecodeError: truncated, bad_dims, bad_slice)."""
    off = _HEAD.size
    if version == 1:
        return 3, 3, 0, 0, (0, 1), off
    if len(payload) < off + _DIMS.size:
        raise DecodeError("truncated", "no dimension bytes after the header")
    c, q = _DIMS.unpack_from(payload, off)
    off += _DIMS.size
    source = 0
    if version >= 3:
        if len(payload) < off + _SOURCE.size:
            raise DecodeError("truncated", "no source id after the dimension bytes")
        (source,) = _SOURCE.unpack_from(payload, off)
        off += _SOURCE.size
    part = (0, 1)
    if version >= 4:
        if len(payload) < off + _SLICE.size:
            raise DecodeError("truncated", "no slice after the source id")
        part = _SLICE.unpack_from(payload, off)
        off += _SLICE.size
        if not (1 <= part[1] <= MAX_SLICES and part[0] < part[1]):
            raise DecodeError(
                "bad_slice", f"slice {part[0]} of {part[1]} (1 to {MAX_SLICES} slices, s < S)"
            )
    if not (1 <= c <= 3 and q <= 3):
        raise DecodeError("bad_dims", f"{c} outputs and {q} inputs (1-3 and 0-3 allowed)")
    return c, q, n, source, part, off


def decode_estimates(
    payload: bytes,
    keep: Callable[[npt.NDArray[np.int64]], npt.NDArray[np.bool_]] | None = None,
) -> EstimateArrays:
    """Parse and validate a binary estimate batch (schema version 1, 2, 3 or 4).

    ``keep`` (a shard's, :func:`fdi_service.cluster.shards.ShardSpec.mine`) marks the ships
    to take from their ids: the other ships' rows are neither copied nor validated (the
    header, the length and the ids are checked for every batch).

    Raises
    ------
    DecodeError
        With ``reason`` one of ``truncated``, ``bad_magic``, ``bad_version``, ``too_large``,
        ``bad_length``, ``bad_fleet``, ``bad_ids``, ``bad_dims``, ``bad_slice``,
        ``non_finite``, ``bad_covariance``.
    """
    if len(payload) < _HEAD.size:
        raise DecodeError("truncated", f"{len(payload)} bytes is shorter than the header")
    magic, version, _flags, filter_id, step, time, n, flen = _HEAD.unpack_from(payload)
    if magic != _MAGIC:
        raise DecodeError("bad_magic", f"magic {magic!r} is not {_MAGIC!r}")
    if version not in ACCEPTED_VERSIONS:
        raise DecodeError(
            "bad_version", f"schema version {version}, this reader knows {list(ACCEPTED_VERSIONS)}"
        )
    if n > MAX_SHIPS_PER_BATCH:
        raise DecodeError("too_large", f"{n} ships in one batch (max {MAX_SHIPS_PER_BATCH})")
    c, q, flag_bytes, source, part, off = _dims_and_source(payload, version, n)
    width = _floats_per_ship(c, q)
    expected = off + flen + 16 * n + flag_bytes + 8 * width * n
    if len(payload) != expected:
        raise DecodeError("bad_length", f"{len(payload)} bytes, header implies {expected}")
    fleet = _fleet_name(bytes(payload[off : off + flen]))
    off += flen
    ids = np.frombuffer(payload, "<i8", n, off).astype(np.int64)
    off += 8 * n
    age = np.frombuffer(payload, "<i8", n, off).astype(np.int64)
    off += 8 * n
    measured = None
    if flag_bytes:
        flag = np.frombuffer(payload, np.uint8, n, off)
        if flag.size and flag.max() > 1:
            raise DecodeError("bad_ids", "a measured flag is neither 0 nor 1")
        measured = flag.astype(bool)
        off += n
    rows = np.frombuffer(payload, "<f8", n * width, off).reshape(n, width)
    if part[1] > 1 and n and not _in_slice(ids.tobytes(), *part):
        raise DecodeError(
            "bad_slice", f"a ship of the batch is not of slice {part[0]} of {part[1]}"
        )
    if keep is not None:
        mask = keep(ids)
        if not mask.all():  # a slice of the shard's own ships is taken whole
            ids, age, rows = ids[mask], age[mask], rows[mask]
            measured = None if measured is None else measured[mask]
            n = int(ids.size)
    if step < 0 or (n and (ids.min() < 0 or age.min() < 0)):
        raise DecodeError("bad_ids", "negative step, ship id or track age")
    # publishers send ids in order; only an unordered batch needs the sort
    if n > 1 and not bool(np.all(ids[1:] > ids[:-1])) and np.unique(ids).size != n:
        raise DecodeError("bad_ids", "duplicate ship id in one batch")
    if not (np.isfinite(rows).all() and np.isfinite(time)):
        raise DecodeError("non_finite", "NaN or inf in the batch")
    nt = c * (c + 1) // 2
    cov = rows[:, _COV_COLUMNS[c]].reshape(n, c, c)  # one gather of the upper triangle
    if n and not _positive_definite(cov):
        raise DecodeError("bad_covariance", "innovation covariance not positive definite")
    a = 2 * c + nt
    return EstimateArrays(
        fleet=fleet,
        filter_id=int(filter_id),
        step=int(step),
        time=float(time),
        ship_ids=ids,
        track_age=age,
        y_pred=rows[:, 0:c].copy(),
        innovation=rows[:, c : 2 * c].copy(),
        innovation_cov=cov,
        u=rows[:, a : a + q].copy(),
        z=rows[:, a + q : a + q + c].copy(),
        measured=measured,
        source=int(source),
        slice_index=int(part[0]),
        slice_count=int(part[1]),
    )


_ROWS = ("ship_ids", "track_age", "y_pred", "innovation", "innovation_cov", "u", "z")


def split_slices(b: EstimateArrays, count: int) -> list[EstimateArrays]:
    """Batch ``b`` cut in ``count`` slices by :func:`~fdi_service.schema.base.ship_slice`:
    slice s holds the ships of slice s, in ``b``'s order, and is put on
    ``estimates_key(fleet, filter, s, count)``. Every slice is returned, empty ones too: a
    reader knows a step's slice is complete when it comes, not when a timeout says so."""
    if check_slice_count(count) == 1:
        return [b]
    of = ship_slice(b.ship_ids, count)
    out = []
    for s in range(count):
        m = of == s
        rows = {name: getattr(b, name)[m] for name in _ROWS}
        meas = None if b.measured is None else b.measured[m]
        out.append(dataclasses.replace(b, **rows, measured=meas, slice_index=s, slice_count=count))
    return out


def merge_slices(parts: list[EstimateArrays]) -> EstimateArrays:
    """The slices of one filter's step (some of them, or all) as one batch, the ships in
    ascending id order (as publishers send them), slice 0 of 1.

    Raises
    ------
    ValueError
        If the parts are not of one fleet, filter, step and source, or share a ship.
    """
    if not parts:
        raise ValueError("no slices to merge")
    first = parts[0]
    key = (first.fleet, first.filter_id, first.step, first.source)
    if any((p.fleet, p.filter_id, p.step, p.source) != key for p in parts):
        raise ValueError("slices of different batches")
    if len(parts) == 1:
        return dataclasses.replace(first, slice_index=0, slice_count=1)
    ids = np.concatenate([p.ship_ids for p in parts])
    order = np.argsort(ids, kind="stable")
    if ids.size > 1 and not bool(np.all(np.diff(ids[order]) > 0)):
        raise ValueError("a ship in two slices of one batch")
    rows: dict[str, Any] = {
        name: np.concatenate([getattr(p, name) for p in parts])[order] for name in _ROWS
    }
    flags = [p.measured for p in parts]
    meas = (
        None
        if all(f is None for f in flags)
        else np.concatenate([p.measured_mask for p in parts])[order]
    )
    return dataclasses.replace(first, **rows, measured=meas, slice_index=0, slice_count=1)
