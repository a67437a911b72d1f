"""The operators' service against real parts: the REST API (filters, history, tracks,
config, calibrate, alarms, metrics), server-sent events, Zenoh health publications, the
health queryable and the liveliness token, bearer tokens, and a kill -9 restart.

One faulty run (d11 +1 % in filter 2 from t = 2100 s) feeds the module's tests; each test
checks what an operator would. Loopback only; every wait is bounded.
"""

from __future__ import annotations

import signal
import sqlite3
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

from clients.api_client import parse_metrics
from fdi_service.schema import FilterHealth
from fdi_service.zenoh_config import zenoh_config

from .procs import (
    ENV,
    STEPS,
    Service,
    SseReader,
    _sim,
    restart_service,
    run_faulty_sim,
    start_service,
)

pytestmark = [pytest.mark.zenoh, pytest.mark.e2e]
ONSET = 2100


@dataclass
class FaultyRun:
    svc: Service
    sse: SseReader
    health: list[FilterHealth]
    replies: dict[str, list[FilterHealth]]
    tokens: list[str]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FaultyRun]:
    import zenoh

    svc = start_service(tmp_path_factory.mktemp("service"))
    health: list[FilterHealth] = []
    replies: dict[str, list[FilterHealth]] = {}
    try:
        with zenoh.open(zenoh_config(connect=[svc.endpoint])) as s:
            sub = s.declare_subscriber(
                "fdi/default/health/*",
                lambda smp: health.append(FilterHealth.model_validate_json(smp.payload.to_bytes())),
            )
            sse = run_faulty_sim(svc, ONSET)
            svc.wait_window_end(STEPS - 51)
            sse.join(timeout=60)
            for sel in ("fdi/default/health/**", "fdi/default/health/1"):
                replies[sel] = [
                    FilterHealth.model_validate_json(r.ok.payload.to_bytes())
                    for r in s.get(sel, timeout=5.0)
                    if r.ok is not None
                ]
            tokens = [
                str(r.ok.key_expr)
                for r in s.liveliness().get("fdi/services/**", timeout=5.0)
                if r.ok
            ]
            sub.undeclare()
        yield FaultyRun(svc, sse, health, replies, tokens)
    finally:
        svc.stop()


def test_events_stream_windows_status_changes_and_alarms(run: FaultyRun) -> None:
    sse = run.sse
    assert sse.error is None and sse.status == 200
    kinds = {e["event"] for e in sse.events}
    assert {"window", "status", "alarm"} <= kinds, kinds
    turned = [e["data"] for e in sse.events if e["event"] == "status"]
    assert [
        (t["filter_id"], t["previous"], t["status"]) for t in turned if t["status"] == "faulty"
    ][:1] == [(2, "healthy", "faulty")]
    assert turned[-1]["window_end"] >= ONSET and "bank:2" in turned[-1]["raised_by"]
    ids = [int(e["id"]) for e in sse.events]
    assert ids == sorted(ids) and len(set(ids)) == len(ids)
    # a client reconnecting with Last-Event-ID gets what it missed, from the kept events
    again = SseReader(
        f"{run.svc.api}/api/v1/fleets/default/events",
        lambda ev: len(ev) >= 3,
        headers={"Last-Event-ID": str(ids[0])},
        timeout=20,
    )
    again.start()
    again.join(timeout=30)
    assert [int(e["id"]) for e in again.events] == ids[1:4]
    assert run.svc.get("/fleets/nowhere/events").status_code == 404


def test_zenoh_health_queryable_and_liveliness(run: FaultyRun) -> None:
    assert {h.filter_id for h in run.health} == {0, 1, 2, 3}
    last = {h.filter_id: h for h in run.health}
    assert last[2].status == "faulty" and last[2].bank is not None and last[2].bank.exceeded
    assert all(last[l].status == "healthy" for l in (0, 1, 3))
    every = run.replies["fdi/default/health/**"]
    assert sorted(h.filter_id for h in every) == [0, 1, 2, 3]
    assert {h.filter_id: h.status for h in every}[2] == "faulty"
    assert [h.filter_id for h in run.replies["fdi/default/health/1"]] == [1]
    instance = run.svc.get("/health").json()["instance"]
    assert run.tokens == [f"fdi/services/{instance}"]


def test_filters_history_tracks_and_alarms(run: FaultyRun) -> None:
    svc = run.svc
    faulty = svc.get("/fleets/default/filters", status="faulty").json()
    assert [f["filter_id"] for f in faulty] == [2]
    assert len(svc.get("/fleets/default/filters", status="healthy").json()) == 3
    r = svc.get("/fleets/default/filters", status="broken")
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "status"]

    # history: pages of 2, newest first, no overlap; a time range
    page = svc.get("/fleets/default/filters/2/history", limit=2).json()
    assert len(page["items"]) == 2 and page["next_before"] is not None
    nxt = svc.get("/fleets/default/filters/2/history", limit=2, before=page["next_before"]).json()
    idx = [i["window_index"] for i in page["items"] + nxt["items"]]
    assert idx == sorted(idx, reverse=True) and len(set(idx)) == 4
    assert all(i["bank"]["filter_id"] == 2 for i in page["items"])
    everything = svc.get("/fleets/default/filters/2/history", limit=1000).json()
    assert everything["next_before"] is None
    early = svc.get("/fleets/default/filters/2/history", until=ONSET).json()["items"]
    assert early and all(i["window_end"] <= ONSET and i["status"] == "healthy" for i in early)
    late = svc.get("/fleets/default/filters/2/history", since=ONSET + 300).json()["items"]
    assert late and all(i["status"] == "faulty" and i["bank"]["exceeded"] for i in late)
    assert svc.get("/fleets/default/filters/9/history").status_code == 404

    # fused tracks of the 8 ships, inside the 2 km x 2 km area
    tracks = svc.get("/fleets/default/tracks").json()
    assert len(tracks["ships"]) == 8
    pts = [p for s in tracks["ships"] for p in s["points"]]
    assert pts and all(-1500 < p[1] < 1500 and -1500 < p[2] < 1500 for p in pts)
    one = svc.get("/fleets/default/tracks", ship=3).json()["ships"]
    assert [s["ship_id"] for s in one] == [3]

    # status transitions: calibrated (4 x calibrating -> healthy), then filter 2 faulty
    alarms = svc.get("/fleets/default/alarms", limit=100).json()
    calibrated = [a for a in alarms if a["previous"] == "calibrating"]
    assert sorted(a["filter_id"] for a in calibrated) == [0, 1, 2, 3]
    to_faulty = [a for a in alarms if a["status"] == "faulty"]
    assert {a["filter_id"] for a in to_faulty} == {2}
    assert all(a["window_end"] >= ONSET and "bank:2" in a["raised_by"] for a in to_faulty)
    only2 = svc.get("/fleets/default/alarms", filter_id=2).json()
    assert {a["filter_id"] for a in only2} == {2}
    # reports: filtered to alarms
    assert all(r["alarm"] for r in svc.get("/fleets/default/reports", alarm=True).json())


def test_metrics_in_prometheus_format(run: FaultyRun) -> None:
    r = httpx.get(f"{run.svc.api}/metrics", timeout=5)
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    values = parse_metrics(r.text)
    assert values['fdi_windows_total{fleet="default"}'] >= 7
    assert values['fdi_filter_status{fleet="default",filter="2",status="faulty"}'] == 1
    assert values['fdi_filter_status{fleet="default",filter="0",status="healthy"}'] == 1
    assert values['fdi_alarms_total{fleet="default"}'] >= 1
    assert values['fdi_ingest_messages_total{stage="processed"}'] >= 4 * STEPS
    assert values['fdi_batch_seconds_count{phase="window"}'] >= 7
    assert "fdi_ingest_queue_depth" in values and "fdi_sse_clients" in values
    assert "# TYPE fdi_ingest_dropped_total counter" in r.text


def test_config_and_calibrate_need_the_token_and_validate(run: FaultyRun) -> None:
    svc = run.svc
    cfg = svc.get("/fleets/default/config").json()
    assert cfg["config"]["alpha"] == 0.01 and cfg["lag_policy"] == "data"
    body = {"json": {"alpha": 0.02}}
    r = svc.send("PUT", "/fleets/default/config", token=None, **body)
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert svc.send("PUT", "/fleets/default/config", token="wrong", **body).status_code == 401

    def bad(payload: dict[str, Any], field: str) -> None:
        r = svc.send("PUT", "/fleets/default/config", json=payload)
        assert r.status_code == 422, r.text
        assert any(field in map(str, d["loc"]) or field in d["msg"] for d in r.json()["detail"])

    bad({"alpha": 2}, "alpha")
    bad({"stride": 300}, "stride")  # must divide N = 2000
    bad({"lag_policy": "fixed"}, "lag_depth")
    bad({"target": "X"}, "target")
    bad({"window": 10}, "window")
    bad({"colour": "red"}, "colour")
    bad({"fused_null": "bootstrap"}, "fused_null")
    bad({"fused_null_dof": 0.5}, "fused_null_dof")

    r = svc.send("PUT", "/fleets/default/config", **body)
    assert r.status_code == 200 and r.json()["config"]["alpha"] == 0.02
    assert r.json()["recalibrating"] is False
    assert svc.get("/fleets/default/config").json()["config"]["alpha"] == 0.02
    # the fused null changes without a recalibration (it uses the learned windows' sums)
    r = svc.send("PUT", "/fleets/default/config", json={"fused_null": "chi2", "fused_null_dof": 9})
    assert r.status_code == 200 and r.json()["recalibrating"] is False
    assert r.json()["config"]["fused_null"] == "chi2" and r.json()["config"]["fused_null_dof"] == 9
    with sqlite3.connect(svc.db) as db:
        assert '"alpha": 0.02' in db.execute("SELECT body FROM config").fetchone()[0]

    # calibrate: the period may not lie in the past (the service keeps no raw samples)
    r = svc.send("POST", "/fleets/default/calibrate", json={"start_step": 10})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "start_step"]
    r = svc.send("POST", "/fleets/default/calibrate", json={"steps": 10})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "steps"]
    assert svc.send("POST", "/fleets/default/calibrate", token=None, json={}).status_code == 401
    r = svc.send("POST", "/fleets/default/calibrate", json={"start_step": 10_000, "steps": 800})
    assert r.status_code == 202, r.text
    assert r.json() == {
        "fleet": "default",
        "state": "calibrating",
        "start_step": 10_000,
        "steps": 800,
    }
    assert svc.get("/fleets/default/calibration").status_code == 404
    assert {f["status"] for f in svc.get("/fleets/default/filters").json()} == {"calibrating"}
    # a change of a calibration option starts a recalibration too
    r = svc.send("PUT", "/fleets/default/config", json={"lag_policy": "fixed", "lag_depth": 30})
    assert r.status_code == 200 and r.json()["recalibrating"] is True
    assert r.json()["lag_policy"] == "fixed"


def test_reads_can_require_the_token_and_the_env_token_wins(tmp_path: Path) -> None:
    svc = start_service(tmp_path, "--protect-reads", env={"FDI_API_TOKEN": "s3cret-token-16ch"})
    try:
        assert not (tmp_path / "api-token").exists()
        assert svc.get("/health").status_code == 401
        assert httpx.get(f"{svc.api}/metrics", timeout=5).status_code == 401
        auth = {"Authorization": "Bearer s3cret-token-16ch"}
        assert httpx.get(f"{svc.api}/api/v1/health", headers=auth, timeout=5).status_code == 200
        assert svc.get("/health", token="s3cret-token-16ch").status_code == 200  # EventSource form
        assert svc.get("/health", token="nope").status_code == 401
        page = httpx.get(f"{svc.api}/", timeout=5)  # the dashboard page asks for the token
        assert page.status_code == 200 and "fleet-fdi" in page.text
    finally:
        svc.stop()
    # without FDI_API_TOKEN a token is generated once, printed, and kept for restarts
    svc = start_service(tmp_path / "gen")
    svc.stop()
    first = svc.token
    assert first in svc.log_path.read_text()
    assert oct((svc.db.parent / "api-token").stat().st_mode & 0o777) == "0o600"
    svc = start_service(tmp_path / "gen")
    svc.stop()
    assert svc.token == first and first not in svc.log_path.read_text()


@pytest.mark.slow
def test_kill_9_loses_no_report_and_monitoring_resumes(tmp_path: Path) -> None:
    svc = start_service(tmp_path)
    steps = 2800  # reference 300-1799, then 4 windows of 250 steps
    subprocess.run(_sim(svc, steps=steps), check=True, timeout=120, capture_output=True, env=ENV)
    seen = svc.wait_window_end(steps - 51)
    returned = {r["window_index"]: r for r in seen}
    cal = svc.get("/fleets/default/calibration").json()
    assert len(returned) == 4
    svc.stop(signal.SIGKILL)
    assert svc.proc.returncode == -signal.SIGKILL

    port = int(svc.api.rsplit(":", 1)[1])
    zport = int(svc.endpoint.rsplit(":", 1)[1])
    svc = start_service(tmp_path, db=svc.db, http_port=port, zenoh_port=zport)
    try:
        stored = {r["window_index"]: r for r in svc.get("/fleets/default/reports").json()}
        assert stored == returned  # every report the API had returned, unchanged
        # the simulator restarts too (steps from 0): the calibration comes back, no reference
        sim = subprocess.Popen(_sim(svc, steps=1000, speed=0.0), env=ENV, stdout=subprocess.DEVNULL)
        svc.wait_fleet()
        fleet = svc.get("/fleets").json()[0]
        assert fleet["state"] == "monitoring"
        assert svc.get("/fleets/default/calibration").json() == cal
        assert sim.wait(timeout=120) == 0
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            now = svc.get("/fleets/default/reports").json()
            if len(now) >= 6:
                break
            time.sleep(0.3)
        new = [r for r in now if r["window_index"] not in returned]
        assert len(new) >= 2 and min(r["window_index"] for r in new) == max(returned) + 1
        assert not any(r["alarm"] for r in new)
        assert "restored" in svc.log_path.read_text()
    finally:
        svc.stop()


@pytest.mark.slow
def test_kill_9_mid_run_while_the_simulator_keeps_publishing(tmp_path: Path) -> None:
    svc = start_service(tmp_path)
    # the simulator runs until the test stops it: it must still be publishing when the
    # restarted service comes back, however slowly this machine starts it
    sim = subprocess.Popen(_sim(svc, steps=60_000, speed=300.0), env=ENV, stdout=subprocess.DEVNULL)
    try:
        svc.wait_window_end(2049, timeout=60)  # calibrated, the first windows tested
        returned = {r["window_index"]: r for r in svc.get("/fleets/default/reports").json()}
        svc.stop(signal.SIGKILL)  # mid-run: a window is being filled
        svc = restart_service(svc, tmp_path)
        stored = {r["window_index"]: r for r in svc.get("/fleets/default/reports").json()}
        assert {k: stored[k] for k in returned} == returned
        # the simulator reconnects by itself; the fleet resumes on its saved calibration
        svc.wait_fleet(timeout=30)
        assert svc.get("/fleets").json()[0]["state"] == "monitoring"
        new = svc.windows_after(max(returned), 3, timeout=60)
        assert not any(r["alarm"] for r in new)
        h = svc.get("/health").json()["ingest"]
        assert h["processed"] > 0 and h["dropped"].get("internal_error", 0) == 0
    finally:
        sim.kill()
        sim.wait()
        svc.stop()


@pytest.mark.slow
def test_simulator_killed_and_restarted_mid_run_service_carries_on(tmp_path: Path) -> None:
    svc = start_service(tmp_path)
    pid = svc.proc.pid
    sim = subprocess.Popen(_sim(svc, steps=6000, speed=300.0), env=ENV, stdout=subprocess.DEVNULL)
    try:
        svc.wait_window_end(2049, timeout=60)  # calibrated, the first windows tested
        sim.send_signal(signal.SIGKILL)  # mid-run, mid-window
        sim.wait()
        svc.wait_idle()  # what was on its way is processed
        before = {r["window_index"]: r for r in svc.get("/fleets/default/reports").json()}
        cal = svc.get("/fleets/default/calibration").json()
        # the simulator starts again from step 0; the service is not touched
        sim = subprocess.Popen(_sim(svc, steps=1400), env=ENV, stdout=subprocess.DEVNULL)
        assert sim.wait(timeout=120) == 0
        health = svc.wait_idle()
        now = svc.get("/fleets/default/reports", limit=1000).json()
        new = [r for r in now if r["window_index"] > max(before)]
        assert len(new) >= 3, svc.log_path.read_text()[-2000:]
        assert all(r["window_end"] < 1400 for r in new)  # windows of the restarted run
        assert not any(r["alarm"] for r in new), (health, [r for r in new if r["alarm"]])
        fleet = svc.get("/fleets").json()[0]
        assert fleet["state"] == "monitoring" and fleet["restarts"] == 1
        # a new run is a new source: it took every filter over from the silent one
        assert fleet["source_takeovers"] == 4 and fleet["other_sources"] == []
        assert svc.get("/fleets/default/calibration").json() == cal  # no new reference
        assert svc.proc.poll() is None and svc.proc.pid == pid
        assert svc.get("/health").json()["ingest"]["dropped"].get("internal_error", 0) == 0
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.wait()
        svc.stop()
