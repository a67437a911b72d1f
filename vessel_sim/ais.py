"""Recorded AIS position reports: readers of the common formats, and their cleaning.

Formats (``--format``; ``auto`` recognises the first four by their header):

``noaa``       NOAA MarineCadastre, ``MMSI,BaseDateTime,LAT,LON,SOG,COG,Heading,...``
``dma``        Danish Maritime Authority, ``# Timestamp,Type of mobile,MMSI,Latitude,
               Longitude,Navigational status,ROT,SOG,COG,Heading,...`` (times dd/mm/yyyy)
``stonesoup``  the Stone Soup demo CSV, ``Time,MMSI,Latitude_degrees,Longitude_degrees,
               COG_degrees,SOG_knots``
``generic``    ``mmsi,time,lat,lon[,sog,cog,heading]``; other names through a column map
               (``{"time": "ts", ...}``); times ISO 8601 or seconds
``nmea``       raw ``!AIVDM`` / ``!AIVDO`` sentences, one per line, each with its receive
               time: a tag block ``\\c:<unix seconds>*hh\\`` or a leading ISO time or number
               (decoded by pyais: ``pip install 'fleet-fdi[ais]'``)

Times without a zone are taken as UTC. Units on output: speed over ground [m/s], course and
heading [rad] counter-clockwise from east (the plane's x axis), NaN where not available.
:func:`clean` drops what cannot be a fix and counts every row it drops by reason.
"""

from __future__ import annotations

import csv
import gzip
import io
import math
import re
from collections import Counter
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["FORMATS", "AisReports", "clean", "detect_format", "read_reports"]

Array = npt.NDArray[np.float64]
FORMATS = ("auto", "noaa", "dma", "stonesoup", "generic", "nmea")
KNOT = 1852.0 / 3600.0  # [m/s]
#: fastest plausible speed between two fixes of one vessel [m/s] (~78 kn: above any
#: displacement ship and most fast craft; a fix implying more is a corrupt one)
MAX_SPEED = 40.0

# the columns of each CSV format: our name -> its header
_COLUMNS: dict[str, dict[str, str]] = {
    "noaa": {
        "mmsi": "MMSI",
        "time": "BaseDateTime",
        "lat": "LAT",
        "lon": "LON",
        "sog": "SOG",
        "cog": "COG",
        "heading": "Heading",
    },
    "dma": {
        "mmsi": "MMSI",
        "time": "# Timestamp",
        "lat": "Latitude",
        "lon": "Longitude",
        "sog": "SOG",
        "cog": "COG",
        "heading": "Heading",
        "mobile": "Type of mobile",
    },
    "stonesoup": {
        "mmsi": "MMSI",
        "time": "Time",
        "lat": "Latitude_degrees",
        "lon": "Longitude_degrees",
        "sog": "SOG_knots",
        "cog": "COG_degrees",
    },
    "generic": {
        "mmsi": "mmsi",
        "time": "time",
        "lat": "lat",
        "lon": "lon",
        "sog": "sog",
        "cog": "cog",
        "heading": "heading",
    },
}


@dataclass
class AisReports:
    """Position reports, one row each: ``mmsi`` (n,) int64, ``t`` (n,) [s, Unix UTC],
    ``lat``, ``lon`` [deg], ``sog`` [m/s], ``cog`` and ``heading`` [rad, from east
    counter-clockwise]; ``dropped`` counts the rows left out, by reason; ``rows`` is the
    number of data rows read."""

    mmsi: npt.NDArray[np.int64]
    t: Array
    lat: Array
    lon: Array
    sog: Array
    cog: Array
    heading: Array
    rows: int = 0
    dropped: Counter[str] = field(default_factory=Counter)

    @property
    def n(self) -> int:
        return int(self.mmsi.size)

    def select(self, index: npt.NDArray[Any]) -> AisReports:
        """The reports at ``index`` (a mask or positions, in that order); counts kept."""
        return AisReports(
            self.mmsi[index],
            self.t[index],
            self.lat[index],
            self.lon[index],
            self.sog[index],
            self.cog[index],
            self.heading[index],
            self.rows,
            Counter(self.dropped),
        )

    def take(self, keep: npt.NDArray[np.bool_], reason: str) -> AisReports:
        """The reports where ``keep``; the others counted under ``reason``."""
        out = self.select(keep)
        if int((~keep).sum()):
            out.dropped[reason] += int((~keep).sum())
        return out


# ---------------------------------------------------------------- parsing helpers
def _time(text: str) -> float:
    s = text.strip()
    try:
        return float(s)
    except ValueError:
        pass
    if re.match(r"^\d{2}/\d{2}/\d{4}", s):  # DMA: dd/mm/yyyy HH:MM:SS
        dt = datetime.strptime(s, "%d/%m/%Y %H:%M:%S")
    else:
        dt = datetime.fromisoformat(s.replace("Z", "+00:00"))
    if dt.tzinfo is None:
        dt = dt.replace(tzinfo=UTC)
    return dt.timestamp()


def _float(text: str | None) -> float:
    if text is None or not text.strip():
        return math.nan
    return float(text)


def _angle(deg: float, unavailable: float) -> float:
    """Compass degrees (from north, clockwise) -> radians from east, counter-clockwise."""
    if not math.isfinite(deg) or deg >= unavailable or deg < 0:
        return math.nan
    return math.atan2(math.cos(math.radians(deg)), math.sin(math.radians(deg)))


def detect_format(header: str) -> str:
    """The CSV format of a header line (ValueError if none fits)."""
    names = [h.strip() for h in header.strip().split(",")]
    for fmt in ("noaa", "dma", "stonesoup"):
        cols = _COLUMNS[fmt]
        if all(cols[k] in names for k in ("mmsi", "time", "lat", "lon")):
            return fmt
    if "!AIVD" in header:
        return "nmea"
    low = [n.lower() for n in names]
    if all(k in low for k in ("mmsi", "time", "lat", "lon")):
        return "generic"
    raise ValueError(f"unknown AIS format, header {header.strip()[:80]!r}")


# ---------------------------------------------------------------- readers
def read_reports(
    path: str | Path, fmt: str = "auto", columns: dict[str, str] | None = None
) -> AisReports:
    """Read the position reports of ``path`` (module docstring; ``.gz`` files too); bad rows
    are counted in ``dropped``."""
    p = Path(path)
    if p.suffix == ".gz":
        with gzip.open(p, "rt", encoding="utf-8", errors="replace") as fh:
            text = fh.read()
    else:
        text = p.read_text(encoding="utf-8", errors="replace")
    first = text.split("\n", 1)[0]
    if fmt == "auto":
        fmt = detect_format(first)
    if fmt == "nmea":
        return _read_nmea(text)
    if fmt not in _COLUMNS:
        raise ValueError(f"format {fmt!r}: one of {FORMATS}")
    cols = dict(_COLUMNS[fmt])
    if columns:
        cols.update(columns)
    reader = csv.DictReader(io.StringIO(text))
    header = {h.strip().lower(): h for h in (reader.fieldnames or [])}
    if fmt == "generic":  # case-insensitive names
        cols = {k: header.get(v.lower(), v) for k, v in cols.items()}
    missing = [cols[k] for k in ("mmsi", "time", "lat", "lon") if cols[k] not in header.values()]
    if missing:
        raise ValueError(f"{path}: no column {missing} for the {fmt} format")
    out: dict[str, list[float]] = {k: [] for k in ("mmsi", "t", "lat", "lon", "sog", "cog", "hd")}
    dropped: Counter[str] = Counter()
    rows = 0
    for row in reader:
        rows += 1
        if "mobile" in cols and row.get(cols["mobile"], "Class A") not in ("Class A", "Class B"):
            dropped["not_a_vessel"] += 1
            continue
        try:
            mmsi = int(row[cols["mmsi"]])
            t = _time(row[cols["time"]])
            lat, lon = float(row[cols["lat"]]), float(row[cols["lon"]])
            sog = _float(row.get(cols.get("sog", ""), None))
            cog = _float(row.get(cols.get("cog", ""), None))
            hd = _float(row.get(cols.get("heading", ""), None))
        except (KeyError, TypeError, ValueError):
            dropped["unparsable"] += 1
            continue
        out["mmsi"].append(mmsi)
        out["t"].append(t)
        out["lat"].append(lat)
        out["lon"].append(lon)
        out["sog"].append(sog * KNOT if math.isfinite(sog) and sog < 102.2 else math.nan)
        out["cog"].append(_angle(cog, 360.0))
        out["hd"].append(_angle(hd, 360.0))  # 511 = not available
    return _reports(out, rows, dropped)


def _reports(out: dict[str, list[Any]], rows: int, dropped: Counter[str]) -> AisReports:
    return AisReports(
        np.asarray(out["mmsi"], np.int64),
        np.asarray(out["t"], float),
        np.asarray(out["lat"], float),
        np.asarray(out["lon"], float),
        np.asarray(out["sog"], float),
        np.asarray(out["cog"], float),
        np.asarray(out["hd"], float),
        rows,
        dropped,
    )


_TAG_TIME = re.compile(r"\\(?:[^\\]*,)?c:(\d+(?:\.\d+)?)[^\\]*\\")


def _read_nmea(text: str) -> AisReports:
    """Position reports (types 1-3, 18, 19, 27) of timestamped !AIVDM / !AIVDO lines."""
    try:
        from pyais import decode
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ValueError("--format nmea needs pyais: pip install 'fleet-fdi[ais]'") from exc
    out: dict[str, list[float]] = {k: [] for k in ("mmsi", "t", "lat", "lon", "sog", "cog", "hd")}
    dropped: Counter[str] = Counter()
    rows = 0
    pending: dict[str, list[bytes]] = {}
    for line in text.splitlines():
        if not line.strip():
            continue
        rows += 1
        i = line.find("!AIVD")
        if i < 0:
            dropped["unparsable"] += 1
            continue
        prefix, sentence = line[:i], line[i:].strip()
        m = _TAG_TIME.search(prefix)
        try:
            t = float(m.group(1)) if m else _time(prefix.strip().rstrip(",").strip())
        except ValueError:
            dropped["no_time"] += 1
            continue
        parts = sentence.split(",")
        try:
            count, num, seq = int(parts[1]), int(parts[2]), parts[3]
        except (IndexError, ValueError):
            dropped["unparsable"] += 1
            continue
        if count > 1:
            frag = pending.setdefault(seq, [])
            frag.append(sentence.encode())
            if num < count:
                continue
            sentences, pending[seq] = frag, []
            rows -= count - 1  # one report of several lines
        else:
            sentences = [sentence.encode()]
        try:
            msg = decode(*sentences).asdict()
        except Exception:  # pyais raises its own types for bad checksums and payloads
            dropped["unparsable"] += 1
            continue
        if msg.get("msg_type") not in (1, 2, 3, 18, 19, 27):
            dropped["not_a_position"] += 1
            continue
        sog = _num(msg.get("speed"))
        out["mmsi"].append(int(_num(msg.get("mmsi"))))
        out["t"].append(t)
        out["lat"].append(_num(msg.get("lat")))
        out["lon"].append(_num(msg.get("lon")))
        out["sog"].append(sog * KNOT if sog < 102.2 else math.nan)
        out["cog"].append(_angle(_num(msg.get("course")), 360.0))
        out["hd"].append(_angle(_num(msg.get("heading")), 360.0))
    return _reports(out, rows, dropped)


def _num(v: object) -> float:
    """A decoded field as a float (NaN if absent or not a number)."""
    if isinstance(v, int | float):
        return float(v)
    return math.nan


# ---------------------------------------------------------------- cleaning
def _jumps(r: AisReports) -> npt.NDArray[np.bool_]:
    """Fixes whose implied speed from the previous fix of their vessel exceeds MAX_SPEED
    (equirectangular distance, enough for a plausibility check)."""
    same = np.r_[False, r.mmsi[1:] == r.mmsi[:-1]]
    dlat = np.radians(np.diff(r.lat, prepend=r.lat[:1]))
    dlon = np.radians(np.diff(r.lon, prepend=r.lon[:1])) * np.cos(np.radians(r.lat))
    dist = 6_371_000.0 * np.hypot(dlat, dlon)
    dt = np.maximum(np.diff(r.t, prepend=r.t[:1]), 1.0)
    return same & (dist / dt > MAX_SPEED)


def clean(r: AisReports) -> AisReports:
    """Drop invalid positions, duplicates and implausible jumps, counting each by reason.

    - ``invalid_position``: latitude outside [-90, 90] or longitude outside [-180, 180]
      (AIS sends 91 / 181 for "not available"), or exactly 0, 0;
    - ``duplicate``: a second report of a vessel at the same time (receivers repeat them);
    - ``jump``: a fix that implies more than MAX_SPEED from its vessel's previous fix and to
      its next one (a corrupt position between good ones), and then any fix still implying
      it from the previous kept one.
    The result is sorted by vessel, then time.
    """
    ok = (np.abs(r.lat) <= 90) & (np.abs(r.lon) <= 180) & ~((r.lat == 0) & (r.lon == 0))
    ok &= np.isfinite(r.lat) & np.isfinite(r.lon) & np.isfinite(r.t)
    r = r.take(ok, "invalid_position")
    r = r.select(np.lexsort((r.t, r.mmsi)))
    dup = np.r_[False, (r.mmsi[1:] == r.mmsi[:-1]) & (r.t[1:] == r.t[:-1])]
    r = r.take(~dup, "duplicate")
    for _ in range(8):
        jin = _jumps(r)
        if not jin.any():
            break
        jout = np.r_[jin[1:], False]
        spike = jin & jout
        r = r.take(~(spike if spike.any() else jin), "jump")
    return r
