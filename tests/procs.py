"""Simulator and service as real processes for the end-to-end tests (loopback only)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import httpx

from .conftest import free_port

ENV = dict(os.environ, PYTHONUNBUFFERED="1")
STEPS = 3600  # reference 300-1799, then seven windows of 250 steps (8 ships, N = 2000)


class SseReader(threading.Thread):
    """Reads a server-sent event stream in the background until ``until(events)`` holds,
    the stream ends, or ``timeout`` passes (bounded: it stops by itself)."""

    def __init__(
        self,
        url: str,
        until: Callable[[list[dict[str, Any]]], bool],
        *,
        headers: dict[str, str] | None = None,
        timeout: float = 120.0,
    ) -> None:
        super().__init__(daemon=True)
        self.url, self.until, self.headers, self.timeout = url, until, headers or {}, timeout
        self.events: list[dict[str, Any]] = []
        self.status: int | None = None
        self.error: BaseException | None = None

    def run(self) -> None:
        deadline = time.monotonic() + self.timeout
        try:
            t = httpx.Timeout(5.0, read=20.0)
            with httpx.stream("GET", self.url, headers=self.headers, timeout=t) as r:
                self.status = r.status_code
                ev: dict[str, Any] = {}
                for line in r.iter_lines():
                    if line.startswith(("id:", "event:", "data:")):
                        k, _, v = line.partition(":")
                        ev[k] = v.strip()
                    elif line == "" and "data" in ev:
                        ev["data"] = json.loads(ev["data"])
                        self.events.append(ev)
                        ev = {}
                        if self.until(self.events):
                            return
                    if time.monotonic() > deadline:
                        return
        except BaseException as exc:  # reported by the test that reads .error
            self.error = exc


@dataclass
class Service:
    api: str
    endpoint: str
    db: Path
    proc: subprocess.Popen[bytes]
    log: IO[str]
    log_path: Path

    @property
    def token(self) -> str:
        return (self.db.parent / "api-token").read_text().strip()

    def get(self, path: str, **params: object) -> httpx.Response:
        return httpx.get(f"{self.api}/api/v1{path}", params=params, timeout=5)

    def send(self, method: str, path: str, *, token: str | None = "", **kw: Any) -> httpx.Response:
        """A request with the service's token ('' = the right one, None = none)."""
        headers = {} if token is None else {"Authorization": f"Bearer {token or self.token}"}
        return httpx.request(method, f"{self.api}/api/v1{path}", headers=headers, timeout=5, **kw)

    def wait_window_end(self, t_end: float, timeout: float = 90) -> list[dict[str, Any]]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            r = self.get("/fleets/default/reports", limit=100)
            if r.status_code == 200 and r.json() and r.json()[0]["window_end"] >= t_end:
                return list(reversed(r.json()))
            time.sleep(0.3)
        raise AssertionError(f"no report up to {t_end} s within {timeout} s")

    def wait_idle(self, timeout: float = 60, quiet: float = 0.5) -> dict[str, Any]:
        """Wait until the ingest queue is empty and no message arrived or was processed for
        ``quiet`` seconds; returns /health's ingest block (a sleep is not enough on a loaded
        machine: the queue may still hold seconds of batches)."""
        deadline = time.monotonic() + timeout
        last: tuple[int, int, int] | None = None
        while time.monotonic() < deadline:
            h = self.get("/health").json()["ingest"]
            now = (h["received"], h["processed"], h["dropped_total"])
            if h["queue_depth"] == 0 and now == last:
                return dict(h)
            last = now if h["queue_depth"] == 0 else None
            time.sleep(quiet)
        raise AssertionError(f"the service did not go idle within {timeout} s")

    def wait_fleet(self, timeout: float = 30) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.get("/fleets").json():
                return
            time.sleep(0.2)
        raise AssertionError("no fleet appeared")

    def windows_after(self, index: int, count: int, timeout: float) -> list[dict[str, Any]]:
        """Wait (bounded) until ``count`` windows after window ``index`` are reported;
        returns them (AssertionError with the log's tail if they do not come)."""
        deadline = time.monotonic() + timeout
        new: list[dict[str, Any]] = []
        while time.monotonic() < deadline and len(new) < count:
            now = self.get("/fleets/default/reports", limit=1000).json()
            new = [r for r in now if r["window_index"] > index]
            time.sleep(0.3)
        assert len(new) >= count, self.log_path.read_text()[-2000:]
        return new

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            self.proc.wait(timeout=15)
        self.log.close()


def start_service(
    tmp: Path,
    *args: str,
    db: Path | None = None,
    http_port: int | None = None,
    zenoh_port: int | None = None,
    env: dict[str, str] | None = None,
    max_files: int | None = None,
    listen: bool = True,
) -> Service:
    """``fdi-service`` on free loopback ports (or the given ones), waiting until it answers;
    ``max_files``: its descriptor limit (``ulimit -n``); ``listen`` False: no Zenoh listen
    endpoint (a client of a router, from its ``--zenoh-config``)."""
    hp, zp = http_port or free_port(), zenoh_port or free_port()
    endpoint = f"tcp/127.0.0.1:{zp}"
    db = db or tmp / "fdi.sqlite"
    tmp.mkdir(parents=True, exist_ok=True)
    n = len(list(tmp.glob("service*.log")))
    log_path = tmp / f"service{n}.log"
    log = open(log_path, "w")  # closed by Service.stop
    cmd = [sys.executable, "-m", "fdi_service", "--db", str(db), "--http", f"127.0.0.1:{hp}"]
    proc = subprocess.Popen(
        [*cmd, *(["--zenoh-listen", endpoint] if listen else []), *args],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=ENV if env is None else {**ENV, **env},
        preexec_fn=None if max_files is None else lambda: _limit_files(max_files),
    )
    svc = Service(f"http://127.0.0.1:{hp}", endpoint, db, proc, log, log_path)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            if svc.get("/health").status_code in (200, 401):
                return svc
        except httpx.HTTPError:
            time.sleep(0.2)
    proc.kill()
    proc.wait()
    log.close()
    raise AssertionError("service did not start: " + log_path.read_text())


def restart_service(svc: Service, tmp: Path) -> Service:
    """A new ``fdi-service`` on the stopped (or killed) one's database and ports."""
    port, zport = int(svc.api.rsplit(":", 1)[1]), int(svc.endpoint.rsplit(":", 1)[1])
    return start_service(tmp, db=svc.db, http_port=port, zenoh_port=zport)


def _limit_files(n: int) -> None:
    import resource

    resource.setrlimit(resource.RLIMIT_NOFILE, (n, resource.getrlimit(resource.RLIMIT_NOFILE)[1]))


def _sim(svc: Service, *args: str, steps: int = STEPS, speed: float = 0.0) -> list[str]:
    return [
        sys.executable,
        "-m",
        "vessel_sim",
        "run",
        "--speed",
        str(speed),
        "--steps",
        str(steps),
        "--path",
        "eight",
        "--ships",
        "8",
        "--zenoh-connect",
        svc.endpoint,
        *args,
    ]


def run_demo(tmp: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """``fdi demo`` with ``args`` on free loopback ports and a database in ``tmp`` (bounded:
    its own 150 s deadline, killed at 170 s)."""
    return subprocess.run(
        [sys.executable, "-m", "clients.cli", "demo", *args,
         "--http", f"127.0.0.1:{free_port()}", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}",
         "--db", str(tmp / "demo.sqlite"), "--deadline", "150"],
        capture_output=True, text=True, timeout=170, env=ENV, cwd=tmp,
    )  # fmt: skip


def faulty_event(events: list[dict[str, Any]]) -> bool:
    """Whether the event stream has said filter 2 turned faulty."""
    return any(
        e["event"] == "status" and e["data"]["filter_id"] == 2 and e["data"]["status"] == "faulty"
        for e in events
    )


def run_faulty_sim(svc: Service, onset: float) -> SseReader:
    """The seeded fleet (STEPS steps) with d11 +1 % in filter 2 from ``onset`` [s] through
    ``svc``, to its end; returns the event-stream reader started when the fleet appeared
    (it reads until filter 2 turns faulty: join it)."""
    sim = subprocess.Popen(
        _sim(svc, "--fault", f"filter=2,param=d11,change=1%,at={onset:g}"),
        env=ENV,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        svc.wait_fleet()
        sse = SseReader(f"{svc.api}/api/v1/fleets/default/events", faulty_event)
        sse.start()
        assert sim.wait(timeout=180) == 0
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.wait()
    return sse


def start_thin_fleet(tmp: Path) -> Service:
    """A service whose fleet ``thin`` cannot be calibrated: recorded traffic of one ship
    reporting every 90 s, replayed on a 1x1 grid (its reference periods have too few
    samples); returned once the replay is processed (the service runs: stop it)."""
    lines = ["mmsi,time,lat,lon,sog,cog"]
    for t in range(0, 3000, 90):
        lon = -1.0 + 3.0 * t / (111_320.0 * 0.643)
        lines.append(f"1,{t},50.0,{lon:.6f},3.0,90")
    traffic = tmp / "thin.csv"
    traffic.write_text("\n".join(lines) + "\n")
    svc = start_service(
        tmp / "svc", "--fleet", "thin", "--calibration-steps", "50", "--warmup", "0",
        "--window", "200",
    )  # fmt: skip
    sim = subprocess.run(
        [sys.executable, "-m", "vessel_sim", "replay", str(traffic), "--fleet", "thin"]
        + ["--grid", "1x1", "--zenoh-connect", svc.endpoint, "--linger", "1"],
        capture_output=True,
        text=True,
        timeout=120,
        env=ENV,
    )
    if sim.returncode != 0:
        svc.stop()
        raise AssertionError(sim.stderr)
    svc.wait_idle()
    return svc
