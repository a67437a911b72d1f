"""End to end on real parts: simulator and service as processes, real Zenoh sessions on
tcp/127.0.0.1 (multicast scouting off), real uvicorn, real SQLite. Bounded in time."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from fdi_service.schema import AlarmEvent, EstimateArrays, encode_estimates, estimates_key
from fdi_service.zenoh_config import zenoh_config

from .procs import ENV, STEPS, Service, _sim, run_demo, start_service

pytestmark = [pytest.mark.zenoh, pytest.mark.e2e]
ONSET = 2100


@pytest.fixture
def service(tmp_path: Path) -> Iterator[Service]:
    svc = start_service(tmp_path)
    yield svc
    svc.stop()


def _fdi(svc: Service, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "clients.cli",
            *args,
            "--api",
            svc.api,
            "--zenoh-connect",
            svc.endpoint,
        ],
        capture_output=True,
        text=True,
        timeout=60,
        env=ENV,
    )


def test_d11_fault_in_filter_2_is_isolated(service: Service) -> None:
    import zenoh

    alarms: list[AlarmEvent] = []
    conf = zenoh_config(connect=[service.endpoint])
    with zenoh.open(conf) as s:
        sub = s.declare_subscriber(
            "fdi/default/alarms/**",
            lambda smp: alarms.append(AlarmEvent.model_validate_json(smp.payload.to_bytes())),
        )
        subprocess.run(
            _sim(service, "--fault", f"filter=2,param=d11,change=1%,at={ONSET}"),
            check=True,
            timeout=120,
            capture_output=True,
            env=ENV,
        )
        reports = service.wait_window_end(STEPS - 51)
        time.sleep(0.5)
        sub.undeclare()
    before = [r for r in reports if r["window_end"] < ONSET]
    after = [r for r in reports if r["window_start"] >= ONSET]
    assert len(before) >= 1 and len(after) >= 5
    assert not any(r["alarm"] for r in before)
    assert all(r["isolated"][:1] == [2] for r in after), [r["isolated"] for r in after]
    assert all("bank:2" in r["raised_by"] for r in after)

    d = service.get("/fleets/default/diagnosis").json()
    assert d["alarm"] and d["isolated"][0] == 2 and d["status"]["2"] == "faulty"
    assert {"statistic", "dof", "threshold", "p_value"} <= set(d["global"])
    assert [b["filter_id"] for b in d["bank"]] == [0, 1, 2, 3]
    assert len(d["consistency"]) == 4 and d["fused_rules"]
    assert d["fused_ratio"] > 0 and d["fused_null"] in ("chi2", "empirical")
    assert [r["filter_id"] for r in d["sensitivity"]] == d["fused_rules"]
    assert [r["filter_id"] for r in d["minmax"]] == d["fused_rules"]
    assert all(2.5 < c["nis_mean"] < 3.5 for c in d["consistency"])
    f2 = service.get("/fleets/default/filters/2").json()
    assert f2["status"] == "faulty" and f2["bank"]["exceeded"]
    assert any(a.filter_id == 2 and a.status == "faulty" for a in alarms)
    assert not any(a.filter_id in (0, 1, 3) for a in alarms)

    with sqlite3.connect(service.db) as db:
        assert db.execute("SELECT COUNT(*) FROM reports").fetchone()[0] == len(reports)

    r = _fdi(service, "filters", "--check")
    assert r.returncode == 1 and "faulty" in r.stdout
    r = _fdi(service, "diagnosis", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["isolated"][0] == 2
    r = _fdi(service, "reports", "--limit", "3")
    assert r.returncode == 0 and len(r.stdout.strip().splitlines()) == 3


@pytest.mark.slow
def test_fault_free_run_raises_no_alarm(service: Service) -> None:
    subprocess.run(_sim(service), check=True, timeout=120, capture_output=True, env=ENV)
    reports = service.wait_window_end(STEPS - 51)
    assert len(reports) >= 7
    assert not any(r["alarm"] for r in reports), [r["raised_by"] for r in reports]
    health = service.get("/fleets/default/filters").json()
    assert [h["status"] for h in health] == ["healthy"] * 4
    assert _fdi(service, "filters", "--check").returncode == 0
    cal = service.get("/fleets/default/calibration").json()
    assert cal["reference_steps"] == [300, 1799] and cal["p_fused"] == 92
    assert [a["agrees"] for a in cal["armax"]] == [True] * 4  # descriptors match behaviour
    assert len(cal["lag_depth_bank"]) == 4 and cal["window_steps"] > 0
    h = service.get("/health").json()
    assert h["ingest"]["dropped_total"] == 0, h["ingest"]["dropped"]
    assert h["ingest"]["processed"] == h["ingest"]["received"] >= 4 * STEPS


def test_bad_input_and_fault_commands(service: Service) -> None:
    import zenoh

    sim = subprocess.Popen(
        _sim(service, steps=100_000, speed=20.0),
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 30
        while service.get("/fleets").json() == [] and time.monotonic() < deadline:
            time.sleep(0.2)
        # HTTP: invalid parameters name the field; unknown fleet or filter -> 404
        r = service.get("/fleets/default/reports", limit="many")
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "limit"]
        r = service.get("/fleets/default/reports", limit=0)
        assert r.status_code == 422 and "limit" in r.json()["detail"][0]["loc"]
        assert service.get("/fleets/nowhere/filters").status_code == 404
        assert service.get("/fleets/default/filters/99").status_code == 404
        assert service.get("/fleets/default/filters/-1").status_code == 422
        assert service.get("/fleets/default/diagnosis").status_code == 404  # calibrating

        # Zenoh: malformed payloads are counted by reason and dropped
        rng = np.random.default_rng(0)
        good = EstimateArrays(
            fleet="default",
            filter_id=1,
            step=10**9,
            time=0.0,
            ship_ids=np.zeros(1, np.int64),
            track_age=np.zeros(1, np.int64),
            y_pred=np.zeros((1, 3)),
            innovation=np.zeros((1, 3)),
            innovation_cov=np.eye(3)[None],
            u=np.zeros((1, 3)),
            z=np.zeros((1, 3)),
        )
        payload = bytearray(encode_estimates(good))
        nan = bytearray(payload)
        nan[-8:] = np.array([np.nan]).tobytes()
        with zenoh.open(zenoh_config(connect=[service.endpoint])) as s:
            time.sleep(0.5)
            key = estimates_key("default", 1)
            for _ in range(20):
                s.put(
                    key,
                    rng.bytes(int(rng.integers(0, 300))),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
            s.put(key, bytes(nan), congestion_control=zenoh.CongestionControl.BLOCK)
            s.put(
                key,
                b"FDIE" + bytes([7, 0]) + bytes(payload[6:]),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            s.put(
                estimates_key("default", 3),
                bytes(payload),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )  # key says 3, payload says 1
            s.put(
                "fleet/default/filters/1/descriptor",
                b"{not json",
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            time.sleep(1.0)
        h = service.get("/health").json()
        dropped = h["ingest"]["dropped"]
        assert dropped.get("non_finite") == 1
        assert dropped.get("bad_version") == 1
        assert dropped.get("key_mismatch") == 1
        assert dropped.get("bad_descriptor") == 1
        assert sum(dropped.get(k, 0) for k in ("truncated", "bad_magic", "bad_length")) == 20
        assert h["status"] == "ok"

        # fault commands through the CLI (the far-future start keeps the run healthy)
        r = _fdi(
            service, "inject", "--filter", "1", "--param", "d22", "--change", "0.5%", "--at", "1e7"
        )
        assert r.returncode == 0 and r.stdout.startswith("accepted"), r.stderr
        r = _fdi(service, "inject", "--filter", "9", "--param", "d22", "--change", "0.5%")
        assert r.returncode == 1 and "rejected" in r.stdout
        r = _fdi(service, "health", "--json")
        assert r.returncode == 0 and json.loads(r.stdout)["status"] == "ok"
    finally:
        sim.terminate()
        sim.wait(timeout=15)


@pytest.mark.slow
@pytest.mark.parametrize("vessels", ["ships", "mixed"])
def test_demo_isolates_the_injected_fault(tmp_path: Path, vessels: str) -> None:
    r = run_demo(tmp_path, "--exit-after-diagnosis", "--vessels", vessels)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "filter 2 isolated" in r.stdout
    if vessels == "mixed":  # 12 filters, the ships' filter 2 faulty, the other classes healthy
        table = r.stdout[r.stdout.index("filter      status") :]
        rows = [line.split() for line in table.splitlines()[1:13]]
        assert [int(row[0]) for row in rows] == list(range(12))
        assert [row[1] for row in rows] == ["healthy"] * 2 + ["faulty"] + ["healthy"] * 9
