"""What the service does when it is started wrongly or pushed past its bounds, as real
processes on loopback: a bad value is one line naming it and exit 2 (never a traceback), a
second service on one database refuses with the first's pid, and a peer that invents fleet
names cannot grow the service past ``--max-fleets``."""

from __future__ import annotations

import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from fdi_service.schema import descriptor_key
from fdi_service.zenoh_config import zenoh_config
from vessel_sim.fleet import Fleet, FleetConfig

from .conftest import free_port
from .procs import (
    ENV,
    STEPS,
    Service,
    SseReader,
    _sim,
    faulty_event,
    restart_service,
    run_faulty_sim,
    start_service,
    start_thin_fleet,
)

pytestmark = [pytest.mark.e2e]
ONSET = 2100  # the d11 fault's start in the faulty runs [s]

#: (arguments, environment, what the one line says)
SERVICE_CASES = [
    (["--stride", "0"], {}, "--stride (FDI_STRIDE) 0: input should be greater than or equal to 1"),
    (["--alpha", "2"], {}, "--alpha (FDI_ALPHA) 2.0: input should be less than 0.5"),
    (["--window", "10"], {}, "--window (FDI_WINDOW) 10: input should be greater than or equal"),
    (["--http", "127.0.0.1:99999"], {}, "a port in 0-65535, got '127.0.0.1:99999'"),
    (["--db", "{tmp}/notes.txt"], {}, "not an SQLite database (file is not a database)"),
    (["--db", "{tmp}/corrupt.sqlite"], {}, "not an SQLite database"),
    (["--db", "{tmp}"], {}, "a database file is needed, not a folder"),
    (["--db", ""], {}, "a database file is needed, not a folder"),
    (["--fleet", "a/b"], {}, "--fleet: fleet name 'a/b' must match"),
    (["--fleet", "x*"], {}, "--fleet: fleet name 'x*' must match"),
    (["--max-fleets", "0"], {}, "--max-fleets (FDI_MAX_FLEETS) 0: input should be greater"),
    (["--aggregate"], {}, "--cluster-key-file is needed with --shard and --aggregate"),
    (["--shard", "2/2", "--cluster-key-file", "{tmp}/notes.txt"], {}, "K must be in 0 .. N-1"),
    (["--shard", "0/2", "--cluster-key-file", "{tmp}/none"], {}, "No such file or directory"),
    (["--shard", "0/2", "--aggregate"], {}, "a process is one or the other"),
    ([], {"FDI_API_TOKEN": ""}, "FDI_API_TOKEN holds a token of 0 characters: at least 16"),
    ([], {"FDI_API_TOKEN": "short"}, "FDI_API_TOKEN holds a token of 5 characters"),
    ([], {"FDI_WINDOW": "10"}, "--window (FDI_WINDOW) 10"),
    ([], {"FDI_API_READ_TOKEN": "short"}, "FDI_API_READ_TOKEN holds a token of 5 characters"),
    (
        ["--protect-reads"],
        {"FDI_API_TOKEN": "one-token-for-both", "FDI_API_READ_TOKEN": "one-token-for-both"},
        "FDI_API_READ_TOKEN is the write token",
    ),
]


def _one_line(r: subprocess.CompletedProcess[str], message: str) -> None:
    err = r.stderr.strip()
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert message in err and "Traceback" not in err and "\n" not in err, err


@pytest.mark.parametrize(("args", "env", "message"), SERVICE_CASES)
def test_a_bad_service_value_is_one_line_and_exit_2(
    tmp_path: Path, args: list[str], env: dict[str, str], message: str
) -> None:
    (tmp_path / "notes.txt").write_text("not a database\n")
    (tmp_path / "corrupt.sqlite").write_bytes(b"SQLite format 3\x00" + bytes(range(256)) * 8)
    args = [a.replace("{tmp}", str(tmp_path)) for a in args]
    cmd = [sys.executable, "-m", "fdi_service", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"]
    cmd += ["--http", f"127.0.0.1:{free_port()}"]
    if "--db" not in args:
        cmd += ["--db", str(tmp_path / "fdi.sqlite")]
    r = subprocess.run(
        [*cmd, *args], capture_output=True, text=True, timeout=60, env={**ENV, **env}
    )
    _one_line(r, message)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["run", "--ships", "1000000"], "--ships must be in 1..20000, got 1000000"),
        (["run", "--steps", "-1"], "--steps must be >= 1"),
        (["run", "--speed", "-1"], "--speed must be >= 0 (0: as fast as possible), got -1.0"),
        (["run", "--fault", "filter=1,param=d11,change=1%,at=inf"], "at must be finite"),
        (["run", "--fleet", "a/b"], "--fleet: fleet name 'a/b' must match"),
        (["replay", "--fleet", "x*"], "--fleet: fleet name 'x*' must match"),
        (["replay", "--descriptor-every", "0"], "--descriptor-every must be >= 1, got 0"),
    ],
)
def test_a_bad_simulator_value_is_one_line_and_exit_2(args: list[str], message: str) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "vessel_sim", *args, "--zenoh-connect", "tcp/127.0.0.1:9"],
        capture_output=True,
        text=True,
        timeout=60,
        env=ENV,
    )
    _one_line(r, message)


def test_a_second_service_on_one_database_refuses_naming_the_first(tmp_path: Path) -> None:
    first = start_service(tmp_path / "a", db=tmp_path / "shared.sqlite")
    try:
        r = subprocess.run(
            [sys.executable, "-m", "fdi_service", "--db", str(tmp_path / "shared.sqlite")]
            + ["--http", f"127.0.0.1:{free_port()}"]
            + ["--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"],
            capture_output=True,
            text=True,
            timeout=60,
            env=ENV,
        )
        _one_line(r, f"is in use by another fdi-service (pid {first.proc.pid};")
        assert first.get("/health").status_code == 200  # the first is untouched
    finally:
        first.stop()
    # the lock goes with its process: a restart on the file is fine
    again = start_service(tmp_path / "b", db=tmp_path / "shared.sqlite")
    again.stop()


def test_invented_fleets_are_bounded_and_counted(tmp_path: Path) -> None:
    """A peer puts the descriptors of 6 fleets into a ``--fleet '*'`` service bounded at 2:
    two are monitored, the other fleets' 4 x 4 descriptors are dropped as too_many_fleets."""
    import zenoh

    svc = start_service(tmp_path, "--fleet", "*", "--max-fleets", "2")
    try:
        with zenoh.open(zenoh_config(connect=[svc.endpoint])) as s:
            for i in range(6):
                for d in Fleet(FleetConfig(ships=2, fleet=f"f{i}")).descriptors():
                    s.put(
                        descriptor_key(d.fleet, d.filter_id),
                        d.model_dump_json(),
                        congestion_control=zenoh.CongestionControl.BLOCK,
                    )
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                ing = svc.get("/health").json()["ingest"]
                if ing["received"] >= 24 and ing["queue_depth"] == 0:
                    break
                time.sleep(0.2)
        ing = svc.wait_idle()
        assert sorted(f["fleet"] for f in svc.get("/fleets").json()) == ["f0", "f1"]
        assert ing["dropped"].get("too_many_fleets") == 16, ing
        assert svc.proc.poll() is None
    finally:
        svc.stop()


def test_half_sent_requests_beyond_the_descriptor_limit_leave_the_api_answering(
    tmp_path: Path,
) -> None:
    """400 connections that send half a request's headers and wait, against a service
    whose descriptor limit is 256: the connections beyond the bound (256 - 64) are closed
    on accept, the rest when the header timeout (2 s) passes; /health answers again, and the
    log says both."""
    svc = start_service(tmp_path, "--http-header-timeout", "2", max_files=256)
    host, port = svc.api.removeprefix("http://").split(":")
    socks: list[socket.socket] = []
    try:
        for _ in range(400):
            c = socket.create_connection((host, int(port)), timeout=10)
            c.sendall(b"GET /api/v1/health HTTP/1.1\r\nHost: x\r\n")  # no blank line: half
            socks.append(c)
        closed = 0
        for c in socks:  # each is closed by the server, at once or after the timeout
            c.settimeout(30)
            try:
                closed += c.recv(1) == b""
            except ConnectionResetError:
                closed += 1
        assert closed == len(socks)
        assert svc.get("/health").status_code == 200 and svc.proc.poll() is None
        log = svc.log_path.read_text()
        assert "lowered to 192" in log and "at the bound" in log, log
        assert "headers took more than 2 s" in log, log
    finally:
        for c in socks:
            c.close()
        svc.stop()


def _faulty_run(svc: Service) -> tuple[SseReader, list[str]]:
    """The seeded fleet with d11 +1 % in filter 2 from ONSET through ``svc`` (the SSE
    stream read until filter 2 turns faulty; the alarm keys seen on Zenoh)."""
    import zenoh

    alarms: list[str] = []
    with zenoh.open(zenoh_config(connect=[svc.endpoint])) as s:
        sub = s.declare_subscriber(
            "fdi/default/alarms/*", lambda smp: alarms.append(str(smp.key_expr))
        )
        sse = run_faulty_sim(svc, ONSET)
        svc.wait_window_end(STEPS - 51)
        sse.join(timeout=60)
        svc.wait_idle()
        sub.undeclare()
    return sse, alarms


@pytest.mark.slow
def test_a_full_database_keeps_the_alarms_going_and_says_so(tmp_path: Path) -> None:
    """The database bounded at 0.05 MiB (SQLite's max_page_count: a real 'database or disk
    is full'): the alarm still goes out on Zenoh and SSE, /filters and /alarms say filter 2
    is faulty, /health is degraded naming the error, the reads serve the windows from memory
    and say which, and the queue bound (4 writes) counts the reports beyond it as lost."""
    svc = start_service(tmp_path, "--db-max-mb", "0.05", "--store-queue", "4")
    try:
        sse, alarms = _faulty_run(svc)
        assert faulty_event(sse.events) and "fdi/default/alarms/2" in alarms
        filters = {f["filter_id"]: f["status"] for f in svc.get("/fleets/default/filters").json()}
        assert filters[2] == "faulty"
        transitions = svc.get("/fleets/default/alarms").json()
        assert any(t["filter_id"] == 2 and t["status"] == "faulty" for t in transitions)
        health = svc.get("/health").json()
        store = health["store"]
        assert health["status"] == "degraded" and "full" in store["error"], health
        assert any(p.startswith("store: ") for p in health["problems"])
        assert store["lost"] > 0 and store["unstored"]["default"]
        r = svc.get("/fleets/default/reports")
        newest = r.json()[0]["window_index"]
        assert str(newest) in r.headers["X-FDI-Unstored"].split(",")
        metrics = httpx.get(f"{svc.api}/metrics", timeout=5).text
        assert f"fdi_store_lost_total {store['lost']}" in metrics
        assert "fdi_store_queue 0" not in metrics
    finally:
        svc.stop()


@pytest.mark.slow
def test_a_locked_database_takes_every_window_in_order_when_it_is_free(tmp_path: Path) -> None:
    """Another writer holds the database's write lock from the first window on: the windows
    wait in memory (health degraded, 'locked'); once it lets go, every window and the
    healthy -> faulty transition are in the file, in order, and health is ok again."""
    svc = start_service(tmp_path)
    holder: sqlite3.Connection | None = None
    try:

        def lock_when_monitoring() -> None:
            nonlocal holder
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline:
                r = svc.get("/fleets/default/reports", limit=1)
                if r.status_code == 200 and r.json():
                    holder = sqlite3.connect(
                        svc.db, isolation_level=None, timeout=30, check_same_thread=False
                    )
                    holder.execute("BEGIN EXCLUSIVE")
                    return
                time.sleep(0.1)

        locker = threading.Thread(target=lock_when_monitoring, daemon=True)
        locker.start()
        sse, _ = _faulty_run(svc)
        locker.join(timeout=30)
        assert holder is not None and faulty_event(sse.events)
        health = svc.get("/health").json()
        assert health["status"] == "degraded" and "locked" in health["store"]["error"], health
        queued = health["store"]["unstored"]["default"]
        holder.execute("ROLLBACK")
        holder.close()
        holder = None
        deadline = time.monotonic() + 60
        while svc.get("/health").json()["store"]["queued"] and time.monotonic() < deadline:
            time.sleep(0.2)
        health = svc.get("/health").json()
        assert health["store"]["queued"] == 0 and health["store"]["error"] is None, health
        with sqlite3.connect(svc.db) as con:
            windows = [r[0] for r in con.execute("SELECT window_index FROM reports ORDER BY id")]
            faulty = con.execute(
                "SELECT COUNT(*) FROM alarms WHERE filter_id = 2 AND status = 'faulty'"
            ).fetchone()[0]
        assert windows == list(range(len(windows))) and set(queued) <= set(windows)
        assert faulty == 1
    finally:
        if holder is not None:
            holder.close()
        svc.stop()


@pytest.mark.slow
def test_kill_9_during_a_store_outage_loses_only_what_waited(tmp_path: Path) -> None:
    """Another writer locks the database once the first windows are stored; the service
    queues the next windows in memory and is killed with -9. What the file holds is intact
    (windows 0..k once each, in order); the restarted service takes the file (the kernel
    dropped the dead one's lock), resumes on its stored calibration and stores new windows
    after k, with health ok."""
    svc = start_service(tmp_path)
    sim = subprocess.Popen(_sim(svc, steps=60_000, speed=300.0), env=ENV, stdout=subprocess.DEVNULL)
    holder = None
    try:
        svc.wait_window_end(2049, timeout=90)  # calibrated, the first windows stored
        holder = sqlite3.connect(svc.db, isolation_level=None, timeout=30)
        holder.execute("BEGIN EXCLUSIVE")
        deadline = time.monotonic() + 90
        while not svc.get("/health").json()["store"]["queued"] and time.monotonic() < deadline:
            time.sleep(0.2)
        waiting = svc.get("/health").json()["store"]
        assert waiting["queued"] and "locked" in waiting["error"], waiting
        svc.stop(signal.SIGKILL)
        holder.execute("ROLLBACK")
        holder.close()
        holder = None
        with sqlite3.connect(svc.db) as con:
            stored = [r[0] for r in con.execute("SELECT window_index FROM reports ORDER BY id")]
        assert stored == list(range(len(stored))) and stored
        svc = restart_service(svc, tmp_path)
        svc.wait_fleet(timeout=30)
        assert svc.get("/fleets").json()[0]["state"] == "monitoring"
        svc.windows_after(max(stored), 2, timeout=90)
        health = svc.get("/health").json()
        assert health["store"]["error"] is None and health["store"]["lost"] == 0, health
    finally:
        if holder is not None:
            holder.close()
        sim.kill()
        sim.wait()
        svc.stop()


@pytest.mark.parametrize(
    ("flags", "refusal"),
    [
        (["--fault-injection", "off"], "this simulator runs with --fault-injection off"),
        (["--fault-injection", "local", "--zenoh-listen", "tcp/0.0.0.0:{port}"], "beyond this"),
        (["--fault-injection", "any", "--zenoh-listen", "tcp/0.0.0.0:{port}"], None),
    ],
)
def test_who_may_send_fault_commands(tmp_path: Path, flags: list[str], refusal: str | None) -> None:
    """``fleet-sim --fault-injection``: off refuses every fault command over Zenoh, local
    (the default) refuses them once the simulator listens beyond loopback, any takes them;
    a refusal is an answer (the ack says why), not a silence."""
    svc = start_service(tmp_path)
    flags = [f.replace("{port}", str(free_port())) for f in flags]
    sim = subprocess.Popen(
        _sim(svc, *flags, steps=100_000, speed=50.0),
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        svc.wait_fleet(timeout=60)
        r = subprocess.run(
            [sys.executable, "-m", "clients.cli", "inject", "--filter", "2", "--param", "d11"]
            + ["--change", "1%", "--zenoh-connect", svc.endpoint, "--timeout", "20"],
            capture_output=True,
            text=True,
            timeout=60,
            env=ENV,
        )
        if refusal is None:
            assert r.returncode == 0 and r.stdout.startswith("accepted: filter 2: d11"), r
        else:
            assert r.returncode == 1 and "fault commands refused" in r.stdout, r
            assert refusal in r.stdout
    finally:
        sim.kill()
        sim.wait()
        svc.stop()


def test_a_read_token_reads_and_cannot_write(tmp_path: Path) -> None:
    """With --protect-reads and FDI_API_READ_TOKEN, reads take either token; writes only the
    write token (a dashboard's token cannot change the service)."""
    write, read = "the-write-token-0123", "the-read-token-0123"
    env = {"FDI_API_TOKEN": write, "FDI_API_READ_TOKEN": read}
    svc = start_service(tmp_path, "--protect-reads", env=env)
    try:
        assert svc.get("/health").status_code == 401
        for t in (read, write):
            assert svc.get("/health", token=t).status_code == 200
            auth = {"Authorization": f"Bearer {t}"}
            assert httpx.get(f"{svc.api}/metrics", headers=auth, timeout=5).status_code == 200
        body = {"json": {"alpha": 0.02}}
        assert svc.send("PUT", "/fleets/default/config", token=read, **body).status_code == 401
        # the write token gets past the check (the fleet is unknown: 404, not 401)
        assert svc.send("PUT", "/fleets/default/config", token=write, **body).status_code == 404
    finally:
        svc.stop()


@pytest.mark.slow
def test_a_stray_descriptor_leaves_the_fleet_monitored_and_is_said(tmp_path: Path) -> None:
    """A peer puts filter 2's descriptor with d11 off by 0.01 % into a monitored fleet: the
    fleet stays monitoring (windows go on), /fleets, /health, the filter's note and a notice
    on ``fdi/default/alarms/notice`` say a changed descriptor is held; the simulator's own
    republished descriptor (every 2,000 steps here) withdraws it.

    The stray is put just after the simulator's own descriptor has been taken (the service's
    steps have passed it), so that the checks have the ~1,950 steps before the next one; with
    the default 200 steps (2 s at speed 100) a busy machine read /health after the
    withdrawal."""
    import zenoh

    svc = start_service(tmp_path)
    sim = subprocess.Popen(
        _sim(svc, "--descriptor-every", "2000", steps=60_000, speed=100.0),
        env=ENV,
        stdout=subprocess.DEVNULL,
    )
    try:
        svc.wait_window_end(2049, timeout=120)  # calibrated, a window tested
        d = Fleet(FleetConfig(ships=8, path="eight")).descriptors()[2]
        stray = d.model_copy(
            update={"parameters": {**d.parameters, "d11": d.parameters["d11"] * 1.0001}}
        )
        notices: list[str] = []
        own = threading.Event()
        with zenoh.open(zenoh_config(connect=[svc.endpoint])) as s:
            s.declare_subscriber(
                "fdi/default/alarms/notice", lambda smp: notices.append(smp.payload.to_string())
            )
            s.declare_subscriber(descriptor_key("default", 2), lambda smp: own.set())
            assert own.wait(90), "the simulator did not put its descriptor again"
            seen = svc.get("/fleets").json()[0]["last_step"]
            deadline = time.monotonic() + 60
            while svc.get("/fleets").json()[0]["last_step"] < seen + 50:
                assert time.monotonic() < deadline, "the service's steps did not go on"
                time.sleep(0.1)
            s.put(
                descriptor_key("default", 2),
                stray.model_dump_json(),
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                fleet = svc.get("/fleets").json()[0]
                if fleet["pending_descriptors"] and notices:
                    break
                time.sleep(0.1)
            health = svc.get("/health").json()
        (notice,) = (json.loads(n) for n in notices)  # an event on the alarms channel
        assert notice["kind"] == "descriptor_changed" and notice["filter_id"] == 2, notice
        (f2,) = [f for f in svc.get("/fleets/default/filters").json() if f["filter_id"] == 2]
        assert f2["status"] == "healthy" and "changed descriptor held" in f2["note"], f2
        assert (
            fleet["state"] == "monitoring" and "parameters.d11" in fleet["pending_descriptors"]["2"]
        )
        assert fleet["descriptor_changes"] == 1
        assert health["status"] == "degraded"
        assert any("filter 2: a changed descriptor" in p for p in health["problems"]), health
        windows = fleet["windows"]
        deadline = time.monotonic() + 120  # the simulator republishes its own every 200 steps
        while time.monotonic() < deadline:
            fleet = svc.get("/fleets").json()[0]
            if not fleet["pending_descriptors"] and fleet["windows"] > windows:
                break
            time.sleep(0.2)
        assert fleet["pending_descriptors"] == {} and fleet["state"] == "monitoring", fleet
        assert fleet["windows"] > windows
    finally:
        sim.kill()
        sim.wait()
        svc.stop()


def test_a_calibration_that_cannot_succeed_is_said_everywhere(tmp_path: Path) -> None:
    """Recorded traffic too thin to calibrate on (one ship reporting every 90 s), replayed
    into the service as processes: the fleet says calibration_failed with the reason and
    retries on new periods, /health is degraded, every filter is unmonitored (never healthy
    without a test) and ``fdi filters --check`` exits 1."""
    svc = start_thin_fleet(tmp_path)
    try:
        fleet = svc.get("/fleets").json()[0]
        assert fleet["state"] == "calibration_failed" and fleet["calibration_failures"] >= 2
        assert "too few" in fleet["calibration_error"], fleet
        health = svc.get("/health").json()
        assert health["status"] == "degraded"
        assert any("calibration failed" in p for p in health["problems"]), health
        filters = svc.get("/fleets/thin/filters").json()
        assert {f["status"] for f in filters} == {"unmonitored"}
        assert all("too few" in f["note"] for f in filters), filters
        cal = svc.get("/fleets/thin/calibration")
        assert cal.status_code == 404 and "calibration failed" in cal.json()["detail"]
        check = subprocess.run(
            [sys.executable, "-m", "clients.cli", "filters", "--api", svc.api, "--fleet", "thin"]
            + ["--check"],
            capture_output=True,
            text=True,
            timeout=30,
            env=ENV,
        )
        assert check.returncode == 1, check.stdout + check.stderr
        assert "unmonitored" in check.stdout and "too few" in check.stdout, check.stdout
    finally:
        svc.stop()


@pytest.mark.slow
def test_a_second_simulator_on_the_fleet_is_said_and_kept_out(tmp_path: Path) -> None:
    """A second simulator started on the same fleet name with another grid, while the first
    is in its reference period: within a few steps /fleets names the second source and
    /health is degraded; the event stream and Zenoh carry one second_source notice; its
    batches are counted as other_source and logged once; the first's calibration is made on
    its own steps (no restart) and the fleet monitors as if alone."""
    import zenoh

    svc = start_service(tmp_path)
    first = subprocess.Popen(_sim(svc, steps=3000, speed=100.0), env=ENV, stdout=subprocess.DEVNULL)
    second = None
    notices: list[str] = []
    try:
        sse = SseReader(
            f"{svc.api}/api/v1/fleets/default/events",
            lambda evs: any(e["event"] == "notice" for e in evs),
        )
        svc.wait_fleet()
        sse.start()
        with zenoh.open(zenoh_config(connect=[svc.endpoint])) as s:
            s.declare_subscriber(
                "fdi/default/alarms/notice", lambda smp: notices.append(smp.payload.to_string())
            )
            second = subprocess.Popen(
                # slow (10 steps/s): the first would have to stall for 2 s of the second's
                # steps to lose its filters, which no busy machine does
                _sim(svc, "--grid", "3x3", "--seed", "9", steps=150, speed=10.0),
                env=ENV,
                stdout=subprocess.DEVNULL,
            )
            deadline = time.monotonic() + 90
            fleet: dict[str, Any] = {}
            while time.monotonic() < deadline:
                fleet = svc.get("/fleets").json()[0]
                if fleet["other_sources"] and fleet["other_sources"][0]["active"]:
                    break
                time.sleep(0.1)
            health = svc.get("/health").json()
            (other,) = fleet["other_sources"]
            assert other["active"] and set(other["filters"]) == {0, 1, 2, 3}, fleet
            assert other["source"] not in fleet["sources"].values()
            assert len(set(fleet["sources"].values())) == 1  # every filter: the first's
            assert health["status"] == "degraded", health
            assert any("a second source" in p for p in health["problems"]), health
            assert health["ingest"]["dropped"].get("other_source", 0) > 0
            sse.join(timeout=60)
            (ev,) = [e for e in sse.events if e["event"] == "notice"]
            assert ev["data"]["kind"] == "second_source" and ev["data"]["source"] == other["source"]
            deadline = time.monotonic() + 30
            while not notices and time.monotonic() < deadline:
                time.sleep(0.1)
            assert len(notices) == 1 and '"second_source"' in notices[0]
        assert second.wait(timeout=120) == 0
        assert first.poll() is None  # the second ended first: no takeover was due
        assert first.wait(timeout=120) == 0
        svc.wait_idle()
        fleet = svc.get("/fleets").json()[0]
        assert fleet["state"] == "monitoring" and fleet["windows"] >= 1, fleet
        assert fleet["restarts"] == 0 and fleet["source_takeovers"] == 0
        assert not fleet["other_sources"][0]["active"]  # gone: /health no longer says it
        assert not any("a second source" in p for p in svc.get("/health").json()["problems"])
        cal = svc.get("/fleets/default/calibration").json()
        assert cal["reference_steps"][1] < 3000, cal
        log = svc.log_path.read_text()
        assert log.count("a second source") == 1, log
    finally:
        for p in (first, second):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
        svc.stop()


def test_a_read_only_database_is_refused_at_start_naming_it(tmp_path: Path) -> None:
    """A database on a read-only file system (a read-only bind mount as root; file modes for
    any other user) is refused in one line, exit 2, not as 'not an SQLite database'."""
    src, ro = tmp_path / "src", tmp_path / "ro"
    src.mkdir()
    ro.mkdir()
    svc = start_service(src)
    svc.stop()  # a real database, made by the service
    mounted = False
    try:
        if os.geteuid() == 0:
            for cmd in (["mount", "--bind", str(src), str(ro)],
                        ["mount", "-o", "remount,bind,ro", str(ro)]):  # fmt: skip
                r = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
                assert r.returncode == 0, f"{cmd}: {r.stderr} (root needs CAP_SYS_ADMIN here)"
                mounted = True
            db = ro / "fdi.sqlite"
        else:
            db = src / "fdi.sqlite"
            db.chmod(0o444)
            src.chmod(0o555)
        r = subprocess.run(
            [sys.executable, "-m", "fdi_service", "--db", str(db), "--http",
             f"127.0.0.1:{free_port()}", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"],
            capture_output=True, text=True, timeout=60, env=ENV,
        )  # fmt: skip
        _one_line(r, "the file is read-only; the service writes the database")
    finally:
        if mounted:
            subprocess.run(["umount", str(ro)], timeout=30)
        src.chmod(0o755)
