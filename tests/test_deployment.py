"""A sharded deployment as real processes on two simulated hosts (on loopback): an
``fdi-router`` each, the second connected to the first, and every process a Zenoh client of
its host's router, so that they meet only through the routers. Two shards, an active
aggregator and a hot standby; the seeded fleet with d11 +1 % in filter 2.
The active aggregator is killed (-9) mid-run: the standby takes over, no alarm is lost or put
twice, and its reports are the ones the active one wrote; then a shard is killed: the windows
without its ships are reported incomplete, never healthy."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from clients.listener import Listener
from fdi_service.schema import AlarmEvent, Diagnosis
from fdi_service.store import ReportStore
from fdi_service.zenoh_config import zenoh_config

from .conftest import free_port
from .procs import ENV, Service, start_service

pytestmark = [pytest.mark.e2e]
ONSET = 2100  # the d11 fault's start [s]
STEPS = 3900
KEY = "a-deployment-key-for-the-test-of-32b"


def _wait(what: str, ok: Any, timeout: float, log: Path | None = None, fail: bool = True) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = ok()
        if v:
            return v
        time.sleep(0.3)
    if not fail:
        return None
    raise AssertionError(
        f"{what} within {timeout} s" + ("" if log is None else log.read_text()[-3000:])
    )


def _health(svc: Service) -> str:
    try:
        return json.dumps(svc.get("/health").json())
    except Exception as exc:  # a dead service: say so
        return repr(exc)


def _reports(svc: Service) -> list[dict[str, Any]]:
    r = svc.get("/fleets/default/reports", limit=1000)
    return list(reversed(r.json())) if r.status_code == 200 else []


def _deployment(svc: Service) -> dict[str, Any]:
    return dict(svc.get("/health").json()["deployment"])


class Alarms(threading.Thread):
    """Every alarm put on ``fdi/default/alarms/*`` through the router (bounded by stop)."""

    def __init__(self, router: str) -> None:
        super().__init__(daemon=True)
        self.router, self.stop, self.ready = router, threading.Event(), threading.Event()
        self.got: list[dict[str, Any]] = []  # every copy, as put
        self.passed: list[AlarmEvent] = []  # what the clients' Listener passed on
        self.repeated = 0

    def run(self) -> None:
        import zenoh

        with zenoh.open(zenoh_config(connect=[self.router], mode="client")) as s:
            sub = s.declare_subscriber(
                "fdi/default/alarms/*", lambda x: self.got.append(json.loads(x.payload.to_bytes()))
            )
            with Listener(s, "default", on_alarm=self.passed.append) as lis:
                self.ready.set()
                self.stop.wait(600)
                self.repeated = lis.repeated
            sub.undeclare()


def test_two_shards_an_aggregator_and_a_standby_through_a_router(tmp_path: Path) -> None:
    key = tmp_path / "cluster.key"
    key.write_text(KEY + "\n")
    eps = [f"tcp/127.0.0.1:{free_port()}" for _ in (0, 1)]
    routers = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "fdi_service.router",
                "--zenoh-listen",
                eps[h],
                *([] if h == 0 else ["--zenoh-connect", eps[0]]),
            ],
            env=ENV,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )  # fmt: skip
        for h in (0, 1)
    ]
    hosts = []
    for h in (0, 1):
        conf = tmp_path / f"host{h}.json5"
        conf.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [eps[h]]}}))
        hosts.append(("--zenoh-config", str(conf)))
    common = ("--cluster-key-file", str(key))
    procs: list[Service] = []
    sim = None
    alarms = Alarms(eps[1])
    try:
        shards = [  # shard 0 on host 0, shard 1 on host 1
            start_service(
                tmp_path / f"shard{k}", "--shard", f"{k}/2", *common, *hosts[k], listen=False
            )  # fmt: skip
            for k in (0, 1)
        ]
        procs += shards
        active = start_service(
            tmp_path / "a", "--aggregate", "--shards", "2", *common, *hosts[0], listen=False
        )
        procs.append(active)
        _wait("the first aggregator active", lambda: _deployment(active)["active"], 30)
        standby = start_service(
            tmp_path / "b", "--aggregate", "--shards", "2", *common, *hosts[1], listen=False
        )
        procs.append(standby)
        _wait("two aggregators and two shards seen",
              lambda: len(_deployment(standby)["aggregators"]) == 2
              and _deployment(standby)["shards_alive"] == [0, 1], 30)  # fmt: skip
        assert _deployment(standby)["active"] is False
        alarms.start()
        assert alarms.ready.wait(30)
        sim = subprocess.Popen(
            [sys.executable, "-m", "vessel_sim", "run", "--speed", "40", "--steps", str(STEPS),
             "--path", "eight", "--ships", "8", *hosts[0],
             "--fault", f"filter=2,param=d11,change=1%,at={ONSET}"],
            env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        # the active one tests two windows, then dies
        if not _wait(
            "two windows of the active aggregator",
            lambda: len(_reports(active)) >= 2,
            240,
            fail=False,
        ):
            raise AssertionError("\n".join(_health(p) for p in procs))  # fmt: skip
        active.proc.send_signal(signal.SIGKILL)
        active.proc.wait(timeout=15)
        killed_at = len(_reports(standby))
        _wait("the standby active", lambda: _deployment(standby)["active"], 30)
        # a shard dies after a few more windows
        _wait("three windows more", lambda: len(_reports(standby)) >= killed_at + 3, 240,
              standby.log_path)  # fmt: skip
        shard_gone = max(r["window_index"] for r in _reports(standby))
        shards[1].proc.send_signal(signal.SIGKILL)
        shards[1].proc.wait(timeout=15)
        assert sim.wait(timeout=300) == 0
        _wait("an incomplete window",
              lambda: any(r["incomplete_shards"] for r in _reports(standby)),
              60, standby.log_path)  # fmt: skip
        standby.wait_idle()
        expected = {
            f"default:{r['window_index']}:{l}"
            for r in _reports(standby) if r["alarm"] for l in r["isolated"]
        }  # fmt: skip
        # bounded wait for the last alarms on their way to the listener (no fixed sleep)
        _wait("every alarm at the listener",
              lambda: expected <= {_id(a) for a in alarms.got}, 30)  # fmt: skip
    finally:
        alarms.stop.set()
        if sim is not None and sim.poll() is None:
            sim.kill()
            sim.wait()
        for p in procs:
            if p.proc.poll() is None:
                p.stop()
            elif not p.log.closed:
                p.log.close()
        for r in routers:
            r.terminate()
            r.wait(timeout=15)
    alarms.join(timeout=10)

    reports = _reports_of(standby.db)
    theirs = _reports_of(active.db)
    # the standby wrote every window the active one did, the same
    assert theirs and [r.window_index for r in theirs] == [
        r.window_index for r in reports[: len(theirs)]
    ]
    for a, b in zip(theirs, reports, strict=False):
        assert a.model_dump() == b.model_dump()
    tested = [r for r in reports if not r.incomplete_shards]
    after = [r for r in tested if r.window_start >= ONSET]
    assert after and all(r.isolated[:1] == [2] for r in after), [r.summary for r in reports]
    assert not any(r.alarm for r in tested if r.window_end < ONSET)
    # the windows after the shard's death are incomplete: not tested, no filter healthy
    gone = [r for r in reports if r.incomplete_shards]
    assert gone and all(r.window_index > shard_gone - 2 for r in gone)
    for r in gone:
        assert r.incomplete_shards == [1] and not r.alarm
        assert set(r.status.values()) == {"unmonitored"}
    # every alarm of every window reached the listener once: none lost, none twice
    ids = [_id(a) for a in alarms.got]
    assert len(ids) == len(set(ids)), ids
    assert expected == {
        f"default:{r.window_index}:{l}" for r in reports if r.alarm for l in r.isolated
    }
    assert expected and expected <= set(ids), (sorted(expected - set(ids)), ids)
    # the clients' Listener passes each alarm on once, whatever the standby repeated
    assert sorted(a.alarm_id for a in alarms.passed) == sorted(set(ids))
    assert alarms.repeated == len(ids) - len(set(ids))


def _reports_of(db: Path) -> list[Any]:
    store = ReportStore(db)
    try:
        return [Diagnosis.model_validate(r) for r in reversed(store.reports("default", limit=1000))]
    finally:
        store.close()


def _id(alarm: dict[str, Any]) -> str:
    """An alarm's stable id (AlarmEvent.alarm_id)."""
    return AlarmEvent.model_validate(alarm).alarm_id
