"""The failover drill of a sharded deployment on two simulated hosts (issue 22), in one home:
:mod:`benchmarks.sharding` prints its figures and ``tests/test_deployment.py`` asserts on
them.

The layout: an ``fdi-router`` per host on loopback, the second connected to the first, and
every process a Zenoh *client* of its host's router (a ``--zenoh-config`` of
``{mode: "client", connect: ...}``), so that the processes meet only through the routers.
Host 0 runs shard 0, the active aggregator and the simulator (the seeded 8-ship fleet on the
figure-eight, d11 +1 % in filter 2 from ``onset``); host 1 runs shard 1, the standby and an
alarm listener (every copy put, and what :class:`clients.listener.Listener` passes on). The
active aggregator is killed (-9) after its second window, shard 1 three windows after the
takeover. The simulator may cut its batches in slices (``slices``), one per shard: each shard
then subscribes to its own slice. Every wait is bounded; a wait that fails raises
:class:`DrillError` with the tails of the processes' logs.
"""

from __future__ import annotations

import functools
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from clients.listener import Listener
from fdi_service.schema import AlarmEvent, Diagnosis
from fdi_service.store import ReportStore
from fdi_service.zenoh_config import zenoh_config

from .api_load import free_port, wait_http

__all__ = ["DrillError", "DrillRun", "alarm_id", "drill"]

ENV = dict(os.environ, PYTHONUNBUFFERED="1")
KEY = "a-deployment-key-of-sixteen-bytes-or-more"


class DrillError(RuntimeError):
    """A step of the drill that did not happen in its time; the message ends with logs."""


@dataclass
class DrillRun:
    """What the drill saw; the reports are read from the aggregators' databases."""

    onset: float
    #: the standby's and the killed active one's reports, in window order
    standby: list[Diagnosis]
    active: list[Diagnosis]
    #: every alarm copy put on ``fdi/default/alarms/*``, as the host-1 listener got it
    got: list[dict[str, Any]]
    #: what the clients' Listener passed on, and how many repeats it dropped
    passed: list[AlarmEvent]
    repeated: int
    #: the ids of the alarms of the standby's reports when the run ended
    expected: set[str]
    #: the standby's windows at the kill and at its takeover; the takeover's delay [s]
    windows_at_kill: int
    windows_at_takeover: int
    takeover_s: float
    #: the last window the standby had reported when shard 1 was killed
    shard_gone_after: int
    #: the publisher's slices per batch (1: whole batches)
    slices: int = 1
    #: estimate batches' payload bytes received by shard 0, shard 1 and the standby when
    #: shard 1 was killed, and the whole stream's (every batch and slice, as the listener on
    #: host 1 got them) [B]
    received_bytes: dict[str, int] = field(default_factory=dict)
    #: whether the standby still subscribed to the estimate batches then (it should not: its
    #: fleet was calibrated, the shards take them)
    standby_receives: bool = True
    notes: list[str] = field(default_factory=list)

    @property
    def ids(self) -> list[str]:
        """The ids of the alarm copies the listener got, in their order."""
        return [alarm_id(a) for a in self.got]

    @property
    def tested(self) -> list[Diagnosis]:
        """The standby's windows that were tested (every shard's sums in)."""
        return [r for r in self.standby if not r.incomplete_shards]

    @property
    def incomplete(self) -> list[Diagnosis]:
        """The standby's windows some shard's sums were missing from."""
        return [r for r in self.standby if r.incomplete_shards]

    @property
    def after_onset(self) -> list[Diagnosis]:
        """The tested windows that start at or after the fault's onset."""
        return [r for r in self.tested if r.window_start >= self.onset]


def alarm_id(alarm: dict[str, Any]) -> str:
    """An alarm's stable id (:attr:`fdi_service.schema.AlarmEvent.alarm_id`)."""
    return AlarmEvent.model_validate(alarm).alarm_id


class _Proc:
    """An ``fdi-service`` on a free HTTP port of loopback, its log in ``work``."""

    def __init__(self, work: Path, name: str, *args: str) -> None:
        self.name = name
        self.api = f"http://127.0.0.1:{free_port()}/api/v1"
        self.db = work / name / "fdi.sqlite"
        self.db.parent.mkdir(parents=True)
        self.log_path = work / f"{name}.log"
        self.log = open(self.log_path, "w")  # closed by stop
        self.p = subprocess.Popen(
            [sys.executable, "-m", "fdi_service", "--db", str(self.db), "--http",
             self.api.split("/")[2], "--log-level", "WARNING", *args],
            stdout=self.log, stderr=subprocess.STDOUT, env=ENV,
        )  # fmt: skip
        wait_http(f"{self.api}/health")

    def health(self) -> dict[str, Any]:
        return dict(httpx.get(f"{self.api}/health", timeout=10).json())

    def deployment(self) -> dict[str, Any]:
        return dict(self.health()["deployment"])

    def ingest(self) -> dict[str, Any]:
        return dict(self.health()["ingest"])

    def reports(self) -> list[dict[str, Any]]:
        r = httpx.get(f"{self.api}/fleets/default/reports", params={"limit": 1000}, timeout=10)
        return list(reversed(r.json())) if r.status_code == 200 else []

    def kill(self) -> None:
        self.p.send_signal(signal.SIGKILL)
        self.p.wait(timeout=15)

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.terminate()
            self.p.wait(timeout=30)
        self.log.close()


class _Alarms(threading.Thread):
    """Every alarm put on ``fdi/default/alarms/*`` through ``router``, what the clients'
    Listener passes on, and the bytes of every estimate batch and slice (the whole stream,
    as one process would receive it); bounded: it stops on ``stop`` or after 900 s."""

    def __init__(self, router: str) -> None:
        super().__init__(daemon=True)
        self.router, self.stop, self.ready = router, threading.Event(), threading.Event()
        self.got: list[dict[str, Any]] = []
        self.passed: list[AlarmEvent] = []
        self.repeated = 0
        self.stream_bytes = 0

    def _count(self, sample: Any) -> None:
        self.stream_bytes += len(sample.payload.to_bytes())

    def run(self) -> None:
        import zenoh

        with zenoh.open(zenoh_config(connect=[self.router], mode="client")) as s:
            subs: list[Any] = [
                s.declare_subscriber(
                    "fdi/default/alarms/*",
                    lambda x: self.got.append(json.loads(x.payload.to_bytes())),
                ),
                s.declare_subscriber("fleet/default/filters/*/estimates/**", self._count),
            ]
            with Listener(s, "default", on_alarm=self.passed.append) as lis:
                self.ready.set()
                self.stop.wait(900)
                self.repeated = lis.repeated
            for sub in subs:
                sub.undeclare()


def _stored(db: Path) -> list[Diagnosis]:
    store = ReportStore(db)
    try:
        return [Diagnosis.model_validate(r) for r in reversed(store.reports("default", limit=1000))]
    finally:
        store.close()


def _two_hosts(
    work: Path,
) -> tuple[list[str], list[subprocess.Popen[bytes]], list[tuple[str, str]]]:
    """The drill's two simulated hosts: their routers' endpoints, the routers (the second
    connected to the first), and each host's client configuration (``--zenoh-config``)."""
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
        conf = work / f"host{h}.json5"
        conf.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [eps[h]]}}))
        hosts.append(("--zenoh-config", str(conf)))
    return eps, routers, hosts


def _received(shards: list[_Proc], standby: _Proc, alarms: _Alarms) -> tuple[dict[str, int], bool]:
    """The estimate bytes each shard and the standby received, and the stream's (the
    listener's); whether the standby still subscribes to the batches."""
    got = {p.name: int(p.ingest()["estimate_bytes"]) for p in shards}
    health = standby.health()
    got["standby"] = int(health["ingest"]["estimate_bytes"])
    got["stream"] = alarms.stream_bytes
    return got, bool(health["deployment"]["receives_estimates"])


def _until(procs: list[_Proc], what: str, ok: Callable[[], Any], timeout: float) -> Any:
    """``ok()`` once it is true, polled for up to ``timeout`` [s]; DrillError with the tails
    of the processes' logs if it never is."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = ok()
        if v:
            return v
        time.sleep(0.3)
    logs = "".join(f"\n--- {p.name}\n{p.log_path.read_text()[-2000:]}" for p in procs)
    raise DrillError(f"{what}: not within {timeout} s{logs}")


def _stop_all(
    alarms: _Alarms,
    sim: subprocess.Popen[bytes] | None,
    procs: list[_Proc],
    routers: list[subprocess.Popen[bytes]],
) -> None:
    """End the drill's listener, simulator, services and routers (each wait bounded)."""
    alarms.stop.set()
    if sim is not None and sim.poll() is None:
        sim.kill()
        sim.wait()
    _stop_procs(procs, routers)
    alarms.join(timeout=10)


def _stop_procs(procs: list[_Proc], routers: list[subprocess.Popen[bytes]] | None = None) -> None:
    """End the services, then the routers (each wait bounded)."""
    for p in procs:
        p.stop()
    for r in routers or []:
        r.terminate()
        r.wait(timeout=15)


def drill(
    work: Path,
    *,
    steps: int = 3900,
    onset: float = 2100.0,
    speed: float = 40.0,
    slices: int = 1,
    say: Callable[[str], None] = print,
) -> DrillRun:
    """Run the drill of the module docstring in the empty folder ``work`` (its databases,
    configurations and logs stay there); ``say`` gets a line at each stage. With ``slices``
    2 the simulator cuts its batches in 2 slices (``--slices 2``): each shard subscribes to
    its own."""
    key = work / "cluster.key"
    key.write_text(KEY + "\n")
    eps, routers, hosts = _two_hosts(work)
    common = ("--cluster-key-file", str(key))
    procs: list[_Proc] = []
    alarms = _Alarms(eps[1])
    sim: subprocess.Popen[bytes] | None = None

    until = functools.partial(_until, procs)
    try:
        say("  two routers; shards 0 and 1, the active aggregator, the standby")
        for k in (0, 1):  # shard 0 on host 0, shard 1 on host 1
            procs.append(_Proc(work, f"shard{k}", "--shard", f"{k}/2", *common, *hosts[k]))
        active = _Proc(work, "active", "--aggregate", "--shards", "2", *common, *hosts[0])
        procs.append(active)
        until("the first aggregator active", lambda: active.deployment()["active"], 30)
        standby = _Proc(work, "standby", "--aggregate", "--shards", "2", *common, *hosts[1])
        procs.append(standby)

        def everyone() -> bool:
            dep = standby.deployment()
            return len(dep["aggregators"]) == 2 and dep["shards_alive"] == [0, 1]

        until("two aggregators and two shards seen by the standby", everyone, 30)
        if standby.deployment()["active"]:
            raise DrillError("the standby, started second, is active")
        alarms.start()
        if not alarms.ready.wait(30):
            raise DrillError("the alarm listener did not open its session")
        sim = subprocess.Popen(
            [sys.executable, "-m", "vessel_sim", "run", "--speed", str(speed), "--steps",
             str(steps), "--path", "eight", "--ships", "8", "--slices", str(slices), *hosts[0],
             "--fault", f"filter=2,param=d11,change=1%,at={onset:g}"],
            env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        until("two windows of the active aggregator", lambda: len(active.reports()) >= 2, 300)
        say("  killing the active aggregator (-9)")
        active.kill()
        t_kill = time.monotonic()
        at_kill = len(standby.reports())
        until("the standby's takeover", lambda: standby.deployment()["active"], 30)
        takeover_s = time.monotonic() - t_kill
        at_takeover = len(standby.reports())
        until("three windows more", lambda: len(standby.reports()) >= at_takeover + 3, 300)
        shard_gone_after = max(r["window_index"] for r in standby.reports())
        received, standby_receives = _received(procs[:2], standby, alarms)
        say("  killing shard 1 (-9)")
        procs[1].kill()
        if sim.wait(timeout=600) != 0:
            raise DrillError("the simulator failed")
        until("an incomplete window",
              lambda: any(r["incomplete_shards"] for r in standby.reports()), 60)  # fmt: skip
        seen = standby.reports()
        expected = {
            f"default:{r['window_index']}:{l}" for r in seen if r["alarm"] for l in r["isolated"]
        }
        notes = []
        try:  # bounded wait for the last alarms on their way (no fixed sleep)
            until("every alarm at the listener",
                  lambda: expected <= {alarm_id(a) for a in alarms.got}, 30)  # fmt: skip
        except DrillError:
            notes.append("some alarms did not reach the listener in 30 s")
    finally:
        _stop_all(alarms, sim, procs, routers)
    return DrillRun(
        onset=onset,
        standby=_stored(standby.db),
        active=_stored(active.db),
        got=list(alarms.got),
        passed=list(alarms.passed),
        repeated=alarms.repeated,
        expected=expected,
        windows_at_kill=at_kill,
        windows_at_takeover=at_takeover,
        takeover_s=takeover_s,
        shard_gone_after=shard_gone_after,
        slices=slices,
        received_bytes=received,
        standby_receives=standby_receives,
        notes=notes,
    )
