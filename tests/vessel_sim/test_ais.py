"""AIS readers: every format from small fixtures written from its documented columns, and the
cleaning that counts what it drops."""

from __future__ import annotations

import gzip
import math
from pathlib import Path

import numpy as np
import pytest

from vessel_sim.ais import KNOT, clean, detect_format, read_reports
from vessel_sim.replay import sample_path

# NOAA MarineCadastre (https://marinecadastre.gov/ais/, the 2015- file layout)
NOAA = """MMSI,BaseDateTime,LAT,LON,SOG,COG,Heading,VesselName,IMO,CallSign,VesselType,Status,Length,Width,Draft,Cargo,TransceiverClass
367000001,2023-01-01T00:00:00,29.70,-94.90,10.0,90.0,88.0,ONE,,,70,0,100,20,5,70,A
367000001,2023-01-01T00:00:10,29.70,-94.8995,10.0,90.0,511.0,ONE,,,70,0,100,20,5,70,A
367000001,2023-01-01T00:00:10,29.70,-94.8995,10.0,90.0,511.0,ONE,,,70,0,100,20,5,70,A
367000002,2023-01-01T00:00:05,91.0,181.0,102.3,360.0,511.0,TWO,,,70,0,100,20,5,70,A
367000003,not-a-time,29.7,-94.9,1,1,1,THREE,,,70,0,100,20,5,70,A
"""

# Danish Maritime Authority (http://web.ais.dk/aisdata/, dd/mm/yyyy times)
DMA = """# Timestamp,Type of mobile,MMSI,Latitude,Longitude,Navigational status,ROT,SOG,COG,Heading,IMO,Callsign,Name,Ship type,Cargo type,Width,Length,Type of position fixing device,Draught,Destination,ETA,Data source type,A,B,C,D
01/01/2023 00:00:00,Class A,219000001,55.50,10.50,Under way using engine,0.0,12.0,0.0,1,Unknown,,A,Cargo,,20,100,GPS,5,,,AIS,,,,
01/01/2023 00:00:10,Class A,219000001,55.5006,10.50,Under way using engine,0.0,12.0,0.0,1,Unknown,,A,Cargo,,20,100,GPS,5,,,AIS,,,,
01/01/2023 00:00:20,Class A,219000001,57.5006,10.50,Under way using engine,0.0,12.0,0.0,1,Unknown,,A,Cargo,,20,100,GPS,5,,,AIS,,,,
01/01/2023 00:00:30,Class A,219000001,55.5018,10.50,Under way using engine,0.0,12.0,0.0,1,Unknown,,A,Cargo,,20,100,GPS,5,,,AIS,,,,
01/01/2023 00:00:00,Base Station,2190001,55.0,10.0,Unknown value,,,,,Unknown,,,Undefined,,,,Surveyed,,,,AIS,,,,
"""

STONESOUP = """Time,MMSI,Latitude_degrees,Longitude_degrees,COG_degrees,SOG_knots
2016-01-12 13:02:11.218,235070762,50.7730133333333,-1.092935,157.8,5.9
2016-01-12 13:02:21.218,235070762,50.7726,-1.0927,157.8,5.9
2016-01-12 13:02:31.218,235070762,0,0,157.8,5.9
"""

GENERIC = """id,ts,y,x,speed
1,0,50.0,-1.0,2.0
1,20,50.0001,-1.0,2.0
2,5,50.1,-1.1,
"""


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_noaa(tmp_path: Path) -> None:
    r = read_reports(_write(tmp_path, "noaa.csv", NOAA))
    assert r.rows == 5 and r.n == 4 and r.dropped == {"unparsable": 1}
    assert r.sog[0] == pytest.approx(10 * KNOT)
    assert r.cog[0] == pytest.approx(0.0, abs=1e-12)  # 90 deg (east) is the plane's x axis
    assert r.heading[0] == pytest.approx(math.radians(2.0))
    assert math.isnan(r.heading[1])  # 511: not available
    assert math.isnan(r.sog[3]) and math.isnan(r.cog[3])  # 102.3 kn and 360 deg: n/a
    c = clean(r)
    assert c.n == 2 and c.dropped == {"unparsable": 1, "invalid_position": 1, "duplicate": 1}
    assert c.t[1] - c.t[0] == 10.0


def test_dma(tmp_path: Path) -> None:
    r = read_reports(_write(tmp_path, "dma.csv", DMA))
    assert r.dropped == {"not_a_vessel": 1} and r.n == 4
    assert r.cog[0] == pytest.approx(math.pi / 2)  # north
    c = clean(r)
    # the fix 220 km north between two good ones is a spike
    assert c.n == 3 and c.dropped["jump"] == 1
    assert np.all(c.lat < 56)


def test_stonesoup_and_gzip(tmp_path: Path) -> None:
    p = tmp_path / "s.csv.gz"
    with gzip.open(p, "wt") as fh:
        fh.write(STONESOUP)
    assert detect_format(STONESOUP.split("\n", 1)[0]) == "stonesoup"
    c = clean(read_reports(p))
    assert c.n == 2 and c.dropped == {"invalid_position": 1}


def test_generic_with_a_column_map(tmp_path: Path) -> None:
    path = _write(tmp_path, "g.csv", GENERIC)
    with pytest.raises(ValueError, match="no column"):
        read_reports(path, "generic")
    r = read_reports(
        path, "generic", {"mmsi": "id", "time": "ts", "lat": "y", "lon": "x", "sog": "speed"}
    )
    assert r.n == 3 and r.t.tolist() == [0.0, 20.0, 5.0]
    assert r.sog[0] == pytest.approx(2 * KNOT) and math.isnan(r.sog[2])


def test_nmea(tmp_path: Path) -> None:
    pytest.importorskip("pyais", reason="--format nmea needs the [ais] extra")
    from pyais.encode import encode_dict

    one = encode_dict(
        {"type": 1, "mmsi": 235070762, "lat": 50.77, "lon": -1.09, "speed": 5.9, "course": 157.8},
        talker_id="AI",
    )[0].replace("!AIVDO", "!AIVDM")
    b18 = encode_dict(
        {"type": 18, "mmsi": 235000001, "lat": 50.7, "lon": -1.1, "speed": 1.0, "course": 10.0},
        talker_id="AI",
    )[0]
    static = encode_dict({"type": 5, "mmsi": 235070762, "shipname": "TEST"}, talker_id="AI")
    lines = [
        f"\\c:1452603731*00\\{one}",
        f"2016-01-12T13:02:21Z {b18}",
        f"1452603741.5 {static[0]}",
        f"1452603741.5 {static[1]}",
        "1452603750 !AIVDM,1,1,,A,garbage,0*00",
        "no sentence here",
    ]
    path = _write(tmp_path, "feed.nmea", "\n".join(lines) + "\n")
    r = read_reports(path, "nmea")
    assert r.n == 2
    assert r.mmsi.tolist() == [235070762, 235000001]
    assert r.t[0] == 1452603731.0 and r.lat[0] == pytest.approx(50.77, abs=1e-4)
    assert r.dropped == {"not_a_position": 1, "unparsable": 2}
    assert r.rows == 5  # the two lines of the static report are one


def test_the_packaged_sample_as_received() -> None:
    """The Solent file: 18,623 rows, one corrupt fix and three duplicates dropped."""
    r = read_reports(sample_path())
    assert r.rows == 18_623 and not r.dropped
    c = clean(r)
    assert c.dropped == {"duplicate": 3, "jump": 1}
    assert np.unique(c.mmsi).size == 91
    assert (sample_path().parent / "LICENSE.stonesoup").exists()


def test_unknown_format(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown AIS format"):
        read_reports(_write(tmp_path, "x.csv", "a,b,c\n1,2,3\n"))
