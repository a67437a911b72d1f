"""A shard's partial sums of one block: :class:`Partial` and its safe binary form.

A block is ``--partial-steps`` consecutive steps (block b holds the steps k with
k // partial_steps == b), the same on every shard, so the aggregator adds the shards' sums
of a block (:meth:`fdi_service.monitor.sums.WindowSums.joined`) into exactly the sums one
process would have kept of the block. The wire form is data only, never code (no
pickle): ``FDIP``, ``<I`` the length of a JSON header (the block, the scalars, and the name,
dtype -- float64 or int64, little-endian -- and shape of every array), the header, then the
arrays' bytes one after the other. (A first form, an ``.npz`` archive, took 5 ms per partial
to read, most of an 8-shard aggregator's time; this one takes a few hundred microseconds.)
"""

from __future__ import annotations

import dataclasses
import json
import math
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from ..core.consistency import ConsistencySums
from ..monitor.sums import TrackCounts, WindowSums
from ..schema.base import check_fleet_name

__all__ = ["PARTIAL_FORMAT", "Partial", "PartialError", "decode_partial", "encode_partial"]

#: version of the partials' wire form
PARTIAL_FORMAT = 2
_MAGIC = b"FDIP"
_LEN = struct.Struct("<I")
_DTYPES = {"f8": np.dtype("<f8"), "i8": np.dtype("<i8")}
#: largest partial accepted [bytes of the archive]
MAX_PARTIAL_BYTES = 256 << 20
_CONSISTENCY_SCALARS = ("m", "n", "nis", "sq", "sq2")
_CONSISTENCY_ARRAYS = ("w_sum", "lag_n", "lag_sum")


class PartialError(ValueError):
    """A partial that cannot be read; ``reason`` is its drop counter's name."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason


@dataclass(frozen=True)
class Partial:
    """Shard ``shard`` of ``n_shards``: its sums of block ``block`` of fleet ``fleet``.

    ``source`` is the shard process's instance name (a restarted shard has a new one).
    """

    fleet: str
    shard: int
    n_shards: int
    block: int
    sums: WindowSums
    source: str = ""


def encode_partial(p: Partial) -> bytes:
    """The wire form of ``p`` (module docstring)."""
    arrays: dict[str, npt.NDArray[Any]] = {}
    meta: dict[str, Any] = {
        "format": PARTIAL_FORMAT,
        "fleet": p.fleet,
        "shard": p.shard,
        "n_shards": p.n_shards,
        "block": p.block,
        "source": p.source,
    }
    sums: dict[str, Any] = {}
    for f in dataclasses.fields(WindowSums):
        v = getattr(p.sums, f.name)
        if v is None:
            continue
        if isinstance(v, np.ndarray):
            arrays[f.name] = v
        elif isinstance(v, dict):
            sums[f.name] = _encode_dict(f.name, v, arrays)
        elif isinstance(v, frozenset):
            sums[f.name] = sorted(v)
        else:
            sums[f.name] = v
    meta["sums"] = sums
    blobs = []
    listed = []
    # the float arrays first, so that the reader checks them as one run (_arrays)
    for name, a in sorted(arrays.items(), key=lambda kv: kv[1].dtype.kind in "iub"):
        kind = "i8" if a.dtype.kind in "iub" else "f8"
        blobs.append(np.ascontiguousarray(a, dtype=_DTYPES[kind]).tobytes())
        listed.append([name, kind, list(a.shape)])
    meta["arrays"] = listed
    head = json.dumps(meta).encode()
    return b"".join([_MAGIC, _LEN.pack(len(head)), head, *blobs])


def _encode_dict(name: str, d: dict[int, Any], arrays: dict[str, npt.NDArray[Any]]) -> Any:
    out: dict[str, Any] = {}
    for l, v in d.items():
        key = f"{name}/{l}"
        if isinstance(v, np.ndarray):
            arrays[key] = v
            out[str(l)] = "array"
        elif isinstance(v, TrackCounts):
            arrays[key + "/counts"] = v.counts
            if v.sums is not None:
                arrays[key + "/sums"] = v.sums
            out[str(l)] = "tracks"
        elif isinstance(v, ConsistencySums):
            for a in _CONSISTENCY_ARRAYS:
                arrays[f"{key}/{a}"] = getattr(v, a)
            out[str(l)] = {s: getattr(v, s) for s in _CONSISTENCY_SCALARS}
        else:
            out[str(l)] = int(v)
    return out


def decode_partial(payload: bytes) -> Partial:
    """Read a partial (:func:`encode_partial`).

    Raises
    ------
    PartialError
        ``bad_partial`` (not an archive of this format, a field of the wrong type, a shard
        out of its count), ``non_finite`` (NaN or inf in the sums), ``too_large``.
    """
    if len(payload) > MAX_PARTIAL_BYTES:
        raise PartialError("too_large", f"{len(payload)} bytes (max {MAX_PARTIAL_BYTES})")
    if not payload.startswith(_MAGIC) or len(payload) < len(_MAGIC) + _LEN.size:
        raise PartialError("bad_partial", "not a partial (no FDIP header)")
    try:
        (n,) = _LEN.unpack_from(payload, len(_MAGIC))
        off = len(_MAGIC) + _LEN.size
        meta = json.loads(payload[off : off + n])
        arrays = _arrays(payload, off + n, meta["arrays"])
    except PartialError:
        raise
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise PartialError("bad_partial", f"not a partial: {exc}") from None
    try:
        if meta["format"] != PARTIAL_FORMAT:
            raise PartialError("bad_partial", f"format {meta['format']}, not {PARTIAL_FORMAT}")
        fleet = check_fleet_name(str(meta["fleet"]))
        shard, count, block = int(meta["shard"]), int(meta["n_shards"]), int(meta["block"])
        if not (0 <= shard < count and block >= 0):
            raise PartialError("bad_partial", f"shard {shard}/{count}, block {block}")
        sums = _decode_sums(meta["sums"], arrays)
    except PartialError:
        raise
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise PartialError("bad_partial", f"malformed sums: {type(exc).__name__}: {exc}") from None
    return Partial(fleet, shard, count, block, sums, str(meta.get("source", "")))


def _arrays(payload: bytes, off: int, listed: list[Any]) -> dict[str, npt.NDArray[Any]]:
    """The arrays ``listed`` ([name, "f8" | "i8", shape]) read from ``payload`` at ``off``;
    the float ones are checked finite here, each run of adjacent ones in one pass (the
    writer puts them all first: one pass; a check per array was a third of the read).

    Raises
    ------
    PartialError
        ``non_finite``, naming the first array with a NaN or an inf.
    ValueError
        A shape, a size or a kind that does not fit the payload.
    """
    out: dict[str, npt.NDArray[Any]] = {}
    runs: list[list[Any]] = []  # [start byte, end byte, names] of adjacent float arrays
    for name, kind, shape in listed:
        dt = _DTYPES[kind]
        shape = tuple(int(d) for d in shape)
        if any(d < 0 for d in shape):
            raise ValueError(f"{name}: shape {shape}")
        end = off + math.prod(shape) * dt.itemsize
        if end > len(payload):
            raise ValueError(f"{name}: past the end of the partial")
        out[str(name)] = np.frombuffer(payload, dt, math.prod(shape), off).reshape(shape)
        if kind == "f8":
            if runs and runs[-1][1] == off:
                runs[-1][1] = end
                runs[-1][2].append(str(name))
            else:
                runs.append([off, end, [str(name)]])
        off = end
    if off != len(payload):
        raise ValueError(f"{len(payload) - off} bytes after the arrays")
    for start, end, names in runs:
        if not np.isfinite(np.frombuffer(payload, "<f8", (end - start) // 8, start)).all():
            bad = next(n for n in names if not np.isfinite(out[n]).all())
            raise PartialError("non_finite", f"NaN or inf in {bad}")
    return out


def _float(a: npt.NDArray[Any], name: str) -> npt.NDArray[np.float64]:
    """A float array of the partial (checked finite by :func:`_arrays`)."""
    if a.dtype.kind not in "fiu":
        raise PartialError("bad_partial", f"{name}: dtype {a.dtype}")
    return a.astype(np.float64, copy=False)


def _decode_sums(meta: dict[str, Any], arrays: dict[str, npt.NDArray[Any]]) -> WindowSums:
    kw: dict[str, Any] = {}
    for f in dataclasses.fields(WindowSums):
        if f.name in arrays:
            kw[f.name] = _float(arrays[f.name], f.name)
            continue
        if f.name not in meta:
            continue
        v = meta[f.name]
        if f.name == "missing":
            kw[f.name] = frozenset(int(x) for x in v)
        elif isinstance(v, dict):
            kw[f.name] = {int(l): _decode_entry(f"{f.name}/{l}", e, arrays) for l, e in v.items()}
        elif v is None or isinstance(v, int | float):
            kw[f.name] = v
        else:
            raise PartialError("bad_partial", f"{f.name}: {type(v).__name__}")
    sums = WindowSums(**kw)
    if sums.fused_n < 0:
        raise PartialError("bad_partial", f"fused_n {sums.fused_n} < 0")
    return sums


def _decode_entry(key: str, e: Any, arrays: dict[str, npt.NDArray[Any]]) -> Any:
    if e == "array":
        return _float(arrays[key], key)
    if e == "tracks":
        counts = arrays[key + "/counts"]
        if counts.dtype.kind not in "iu" or (counts.size and counts.min() < 0):
            raise PartialError("bad_partial", f"{key}: track counts")
        s = arrays.get(key + "/sums")
        return TrackCounts(counts.astype(np.int64), None if s is None else _float(s, key))
    if isinstance(e, dict):
        scalars = {s: e[s] for s in _CONSISTENCY_SCALARS}
        return ConsistencySums(
            int(scalars["m"]),
            int(scalars["n"]),
            float(scalars["nis"]),
            _float(arrays[key + "/w_sum"], key),
            float(scalars["sq"]),
            float(scalars["sq2"]),
            _float(arrays[key + "/lag_n"], key),
            _float(arrays[key + "/lag_sum"], key),
        )
    if isinstance(e, int) and not isinstance(e, bool):
        return e
    raise PartialError("bad_partial", f"{key}: {e!r}")
