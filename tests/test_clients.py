"""The clients against the real service: the typed sync and async clients, the ``fdi`` CLI
(including ``watch`` on the event stream and the Zenoh-only ``listen``), and the scenario
runner's pass and failure paths, started and attached."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from clients.api_client import (
    AsyncFdiClient,
    FdiClient,
    Invalid,
    NotFound,
    Unauthorized,
    Unreachable,
)
from fdi_service.schema import Diagnosis, FilterHealth, Health

from .conftest import free_port
from .procs import ENV, Service, _sim, start_service

pytestmark = [pytest.mark.zenoh, pytest.mark.e2e]
ONSET = 2100
ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ROOT / "clients" / "scenarios"


@pytest.fixture(scope="module")
def live(
    tmp_path_factory: pytest.TempPathFactory,
) -> Iterator[tuple[Service, subprocess.Popen[bytes]]]:
    """A service and a simulator running a d11 +1 % fault in filter 2 (about 15 s)."""
    svc = start_service(tmp_path_factory.mktemp("clients"))
    sim = subprocess.Popen(
        _sim(svc, "--fault", f"filter=2,param=d11,change=1%,at={ONSET}", steps=3600, speed=250),
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        svc.wait_fleet()
        yield svc, sim
    finally:
        sim.kill()
        sim.wait()
        svc.stop()


@pytest.fixture(scope="module")
def done(live: tuple[Service, subprocess.Popen[bytes]]) -> Service:
    svc, sim = live
    assert sim.wait(timeout=120) == 0
    svc.wait_window_end(3600 - 51)
    return svc


def fdi(svc: Service, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "clients.cli", *args, "--api", svc.api,
         "--zenoh-connect", svc.endpoint, "--token-file", str(svc.db.parent / "api-token")],
        capture_output=True, text=True, timeout=timeout, env=ENV,
    )  # fmt: skip


@pytest.mark.slow
def test_watch_and_listen_follow_the_live_run(
    live: tuple[Service, subprocess.Popen[bytes]],
) -> None:
    svc, sim = live
    # listen until the run is over (a bound of 600 s, never reached), then Ctrl-C: a fixed
    # --duration missed the alarm on a loaded machine, where the run takes longer
    listen = subprocess.Popen(
        [sys.executable, "-m", "clients.cli", "listen", "--json", "--duration", "600",
         "--zenoh-connect", svc.endpoint],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
    )  # fmt: skip
    try:
        r = fdi(svc, "watch", "--json", "--count", "3", timeout=180)
        assert r.returncode == 0, r.stderr
        events = [json.loads(line) for line in r.stdout.splitlines()]
        assert sum(e["event"] == "window" for e in events) == 3
        assert all({"id", "event", "data"} <= set(e) for e in events)
        assert sim.wait(timeout=180) == 0
        svc.wait_window_end(3600 - 51)
        svc.wait_idle()
        listen.send_signal(signal.SIGINT)
        # within its 20 s teardown bound, or exit 1 with every thread's traceback in err
        out, err = listen.communicate(timeout=60)
    finally:
        listen.kill()  # whatever failed above, no process or pipe outlives the test
        listen.communicate()
    assert listen.returncode == 130, err  # Ctrl-C: what it had it printed
    msgs = [json.loads(line) for line in out.splitlines()]
    health = [m for m in msgs if m["kind"] == "health"]
    assert {m["filter_id"] for m in health} == {0, 1, 2, 3}
    assert any(m["kind"] == "alarm" and m["filter_id"] == 2 for m in msgs), msgs[-5:]
    assert any(m["filter_id"] == 2 and m.get("status") == "faulty" for m in health)


def test_sync_client_reads_typed_models_and_maps_errors(done: Service) -> None:
    with FdiClient(done.api, token=done.token) as c:
        h = c.health()
        assert isinstance(h, Health) and h.status == "ok" and h.fleets == ["default"]
        assert c.fleets()[0].grid.rows == 2
        faulty = c.filters("default", status="faulty")
        assert [f.filter_id for f in faulty] == [2] and isinstance(faulty[0], FilterHealth)
        assert c.filter("default", 2).bank is not None
        page = c.history("default", 2, limit=2)
        older = c.history("default", 2, limit=2, before=page.next_before)
        assert page.items[-1].window_index > older.items[0].window_index
        assert len(c.tracks("default", ship=0).ships) == 1
        d = c.diagnosis("default")
        assert isinstance(d, Diagnosis) and d.isolated[:1] == [2]
        assert c.calibration("default").p_fused == 92
        assert all(r.alarm for r in c.reports("default", alarm=True))
        assert any(t.status == "faulty" for t in c.alarms("default", filter_id=2))
        assert "fdi_windows_total" in c.metrics()
        first = next(iter(c.events("default", last_event_id=0)))
        assert first.id == 1 and first.kind in ("status", "window", "alarm")
        with pytest.raises(NotFound):
            c.filters("nowhere")
        with pytest.raises(Invalid) as exc:
            c.set_config("default", stride=300)
        assert "body.stride" in exc.value.fields
        view = c.set_config("default", alpha=0.02)
        assert view.config["alpha"] == 0.02 and not view.recalibrating
    with FdiClient(done.api) as anonymous, pytest.raises(Unauthorized):
        anonymous.set_config("default", alpha=0.03)
    t0 = time.monotonic()
    with FdiClient(f"http://127.0.0.1:{free_port()}", retries=2) as dead:
        with pytest.raises(Unreachable):
            dead.health()
    assert time.monotonic() - t0 < 10


def test_async_client(done: Service) -> None:
    async def main() -> tuple[Health, list[FilterHealth], Diagnosis, int]:
        async with AsyncFdiClient(done.api, token=done.token) as c:
            h, f, d = await asyncio.gather(c.health(), c.filters("default"), c.diagnosis("default"))
            async for ev in c.events("default", last_event_id=0):
                first = ev.id
                break
            with pytest.raises(NotFound):
                await c.diagnosis("nowhere")
            return h, f, d, first

    h, f, d, first = asyncio.run(main())
    assert h.status == "ok" and len(f) == 4 and d.isolated[:1] == [2] and first == 1


def test_cli_commands(done: Service) -> None:
    r = fdi(done, "filters", "--status", "faulty", "--json")
    assert r.returncode == 0 and [f["filter_id"] for f in json.loads(r.stdout)] == [2]
    assert fdi(done, "filters", "--check").returncode == 1
    r = fdi(done, "history", "2", "--limit", "3")
    assert r.returncode == 0 and len(r.stdout.splitlines()) == 3 and "faulty" in r.stdout
    r = fdi(done, "alarms", "--filter-id", "2", "--json")
    assert r.returncode == 0 and any(t["status"] == "faulty" for t in json.loads(r.stdout))
    r = fdi(done, "config", "--set", "alpha=0.015", "--set", "channels=x,y", "--json")
    assert r.returncode == 0, r.stderr
    view = json.loads(r.stdout)
    assert view["config"]["alpha"] == 0.015 and view["config"]["channels"] == ["x", "y"]
    assert view["recalibrating"] is True  # the fused test's channels shape its model
    r = fdi(done, "config", "--set", "stride=300")
    assert r.returncode == 1 and "stride" in r.stderr
    r = fdi(done, "config", "--set", "alpha")
    assert r.returncode == 2 and "KEY=VALUE" in r.stderr
    r = fdi(done, "calibrate", "--start-step", "10")
    assert r.returncode == 1 and "start_step" in r.stderr and "past" in r.stderr
    r = fdi(done, "calibrate", "--steps", "600", "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["state"] == "calibrating"
    r = subprocess.run(
        [sys.executable, "-m", "clients.cli", "config", "--set", "alpha=0.02", "--api", done.api],
        capture_output=True, text=True, timeout=30, env={**ENV, "FDI_API_TOKEN": "wrong"},
    )  # fmt: skip
    assert r.returncode == 1 and "401" in r.stderr


@pytest.mark.slow
def test_scenarios_pass_and_fail_with_clear_messages(tmp_path: Path) -> None:
    report = tmp_path / "report.json"
    wrong = tmp_path / "wrong.toml"
    wrong.write_text(
        (SCENARIOS / "d11_eight.toml")
        .read_text()
        .replace('name = "d11', 'name = "wrong: d11')
        .replace('kind = "isolated"', 'kind = "not_isolated"')
    )
    typo = tmp_path / "typo.toml"
    typo.write_text('name = "typo"\n[[expect]]\nkind = "isolated"\nfiltre = 2\n')
    r = subprocess.run(
        [sys.executable, "-m", "clients.cli", "scenario", "run",
         str(SCENARIOS / "d11_eight.toml"), str(wrong), str(typo), "--report", str(report)],
        capture_output=True, text=True, timeout=400, env=ENV,
    )  # fmt: skip
    assert r.returncode == 1, r.stdout + r.stderr
    out = json.loads(report.read_text())
    assert [o["passed"] for o in out] == [True, False, False]
    assert "PASS d11 +1 % in filter 2 on the figure-eight" in r.stdout
    assert "isolated in window 1 after onset" in r.stdout
    assert "FAIL wrong: d11" in r.stdout
    assert "FAIL  not_isolated filter 2" in r.stdout and "isolated in windows [1, 2" in r.stdout
    assert "expect.0.filtre: Extra inputs are not permitted" in r.stdout
    wrong_checks = out[1]["checks"]
    assert [c["passed"] for c in wrong_checks] == [True, False, True]


@pytest.mark.slow
def test_scenario_attached_to_a_running_service(tmp_path: Path) -> None:
    svc = start_service(tmp_path)
    sim = subprocess.Popen(
        _sim(svc, steps=3700, speed=250), env=ENV, stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        svc.wait_fleet()
        r = subprocess.run(
            [sys.executable, "-m", "clients.cli", "scenario", "run", "--attach",
             str(SCENARIOS / "d11_eight.toml"), "--api", svc.api, "--zenoh-connect",
             svc.endpoint, "--report", str(tmp_path / "r.json")],
            capture_output=True, text=True, timeout=180, env=ENV,
        )  # fmt: skip
        assert r.returncode == 0, r.stdout + r.stderr
        assert "PASS" in r.stdout and "isolated in window 1 after onset" in r.stdout
    finally:
        sim.kill()
        sim.wait()
        svc.stop()
