"""Scripted fault-injection scenarios: a TOML file describes the fleet, a fault schedule and
what the service must conclude; ``fdi scenario run FILE...`` runs it and checks.

A scenario (see ``clients/scenarios/`` for the shipped set)::

    name = "d11 +1 % in filter 2 on the figure-eight"
    [fleet]                       # the simulator (fleet-sim run)
    ships = 8
    grid = "2x2"
    path = "eight"                # circle | eight | complex
    vessel = "supply"             # supply | cybership2
    seed = 0
    local_filter = "kf"           # kf | pf
    shared_sensors = false
    steps = 4000                  # simulated steps; Ts = 1 s
    [service]                     # fdi-service options (names as its flags, with _)
    window = 2000
    physical = true
    [[faults]]
    filter = 2
    param = "d11"
    change = "1%"
    start = 2100                  # simulated time [s]
    end = 3300                    # optional: the fault is repaired then
    [[faults]]                    # other kinds: kind = q_scale | r_scale (filter, a factor)
    sensor = 1                    # or bias_x | bias_y | bias_psi | latency (sensor: cell 1's;
    kind = "bias_x"               # its filter is filter 1), change in m, rad or s
    change = 5
    start = 2100
    [[expect]]
    kind = "isolated"             # the faulty filter is isolated ...
    filter = 2
    within = 2                    # ... within 2 windows of the onset
    [[expect]]
    kind = "no_alarm_before_onset"

Expectation kinds:

- ``isolated`` (filter, within): among the first ``within`` windows that end after the onset
  of the filter's first fault, one isolates the filter; the delay is reported in windows and
  simulated seconds.
- ``recovered`` (filter, within): among the first ``within`` windows that start after the
  filter's fault is repaired, one reports it healthy.
- ``no_alarm_before_onset``: no window that ends before the first fault raises an alarm.
- ``false_alarms`` (at_most): windows alarming about a filter without an active fault.
- ``not_isolated`` (filter): no window isolates the filter.
- ``unrevealable`` (param): some window's summary says the traffic cannot reveal changes of
  that parameter (the service saying so, where the data carry no signal).
- ``detectable_above`` (param, change): every window's smallest detectable change of that
  parameter (90 % power) exceeds ``change``: the service says this fault is below what the
  window can see.
- ``raised`` (filter, test, within): among the first ``within`` windows that end after the
  onset of the filter's first fault, one raises ``test`` (``tuning:2:q_scale``,
  ``sensor:1:bias_x``): the kind of the fault named.

A sensor fault counts as a fault of the filter that uses the sensor (each cell's own; with
``shared_sensors``, every filter's).

Without ``--api`` the runner starts service and simulator on free loopback ports and runs at
full speed; with ``--api`` and ``--zenoh-connect`` it attaches to running ones (fault times
are then simulated times of the running simulator, injected over Zenoh).
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from fdi_service.schema import Diagnosis, FaultCommand, FaultKind, ParameterName, parse_change
from fdi_service.zenoh_config import zenoh_config

from .api_client import FdiClient, FdiError, read_token
from .faults import NoSimulator, inject


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class FleetSpec(_Strict):
    ships: int = Field(8, ge=1, le=10_000)
    grid: str = Field("2x2", pattern=r"^\d+x\d+$")
    path: Literal["circle", "eight", "complex"] = "eight"
    vessel: Literal["supply", "cybership2"] = "supply"
    seed: int = 0
    local_filter: Literal["kf", "pf"] = "kf"
    shared_sensors: bool = False
    steps: int = Field(4000, ge=100, description="Simulated steps to run")
    speed: float = Field(0.0, ge=0, description="Real-time factor; 0 = as fast as possible")
    fleet: str = "default"


class FaultSpec(_Strict):
    filter: int | None = Field(None, ge=0, description="The filter (filter faults)")
    sensor: int | None = Field(None, ge=0, description="The sensor (sensor faults)")
    kind: FaultKind = "param"
    param: ParameterName | None = None
    change: str | float = Field(
        description="param: e.g. '1%' or 0.01; q_scale, r_scale: a factor; bias [m, rad], "
        "latency [s]"
    )
    start: float = Field(ge=0, description="Simulated time the fault starts [s]")
    end: float | None = Field(None, description="Time it is repaired [s]")

    @model_validator(mode="after")
    def _kind_fields(self) -> FaultSpec:
        """The kind's fields and ranges: FaultCommand's checks, as one line."""
        try:
            self.command("default")
        except ValidationError as exc:
            raise ValueError(
                "; ".join(e["msg"].removeprefix("Value error, ") for e in exc.errors())
            ) from None
        except ValueError as exc:  # a change that is not a number
            raise ValueError(str(exc)) from None
        return self

    @property
    def relative(self) -> float:
        """The change in the kind's unit (a relative change for a parameter)."""
        if self.kind == "param":
            return self.change if isinstance(self.change, float) else parse_change(self.change)
        text = str(self.change).strip()
        return float(text[1:] if text[:1] in ("x", "X") else text)

    @property
    def target(self) -> int:
        """The filter the fault shows in: its own, or the one that uses the sensor."""
        return self.filter if self.filter is not None else int(self.sensor or 0)

    def command(self, fleet: str) -> FaultCommand:
        """The fault as a command (``fdi inject``), from ``start`` to ``end``."""
        return FaultCommand.model_validate(
            {
                "fleet": fleet,
                "kind": self.kind,
                "filter_id": self.filter,
                "sensor_id": self.sensor,
                "param": self.param,
                "change": self.relative,
                "at": self.start,
                "end": self.end,
            }
        )

    @property
    def spec(self) -> str:
        """The fault as ``fleet-sim run --fault`` takes it."""
        who = f"filter={self.filter}" if self.filter is not None else f"sensor={self.sensor}"
        what = f"param={self.param}" if self.kind == "param" else f"kind={self.kind}"
        end = f",end={self.end}" if self.end is not None else ""
        return f"{who},{what},change={self.relative},at={self.start}{end}"

    @field_validator("end")
    @classmethod
    def _after(cls, v: float | None, info: Any) -> float | None:
        if v is not None and v <= info.data.get("start", 0.0):
            raise ValueError("end must be after start")
        return v


class Expectation(_Strict):
    kind: Literal[
        "isolated",
        "recovered",
        "no_alarm_before_onset",
        "false_alarms",
        "not_isolated",
        "unrevealable",
        "detectable_above",
        "raised",
    ]
    filter: int | None = Field(None, ge=0)
    test: str | None = Field(None, description="raised: the test, e.g. 'tuning:2:q_scale'")
    within: int = Field(2, ge=1, description="Windows")
    at_most: int = Field(0, ge=0)
    param: ParameterName | None = None
    change: float | None = Field(None, gt=0, description="Relative change, e.g. 0.01")

    def model_post_init(self, _ctx: Any) -> None:
        need = {
            "isolated": ("filter",),
            "recovered": ("filter",),
            "not_isolated": ("filter",),
            "unrevealable": ("param",),
            "detectable_above": ("param", "change"),
            "raised": ("filter", "test"),
        }.get(self.kind, ())
        missing = [n for n in need if getattr(self, n) is None]
        if missing:
            raise ValueError(f"expectation {self.kind!r} needs {', '.join(missing)}")


class Scenario(_Strict):
    name: str
    description: str = ""
    fleet: FleetSpec = Field(default_factory=FleetSpec)
    service: dict[str, Any] = Field(default_factory=dict)
    faults: list[FaultSpec] = Field(default_factory=list)
    expect: list[Expectation] = Field(min_length=1)


class ScenarioError(ValueError):
    """A scenario file that cannot be read or does not validate (the message says where)."""


def load(path: str | Path) -> Scenario:
    """Read and validate one scenario file."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text())
        return Scenario.model_validate(raw)
    except OSError as exc:
        raise ScenarioError(f"{p}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: not TOML: {exc}") from None
    except ValidationError as exc:
        lines = [f"{'.'.join(map(str, e['loc'])) or '(top)'}: {e['msg']}" for e in exc.errors()]
        raise ScenarioError(f"{p}: " + "; ".join(lines)) from None


# ---------------------------------------------------------------- evaluation (pure)
@dataclass
class Check:
    """The outcome of one expectation."""

    expectation: str
    passed: bool
    measured: str


def _ts(reports: list[Diagnosis]) -> float:
    r = next((r for r in reports if r.step_end > 0), None)
    return 1.0 if r is None else r.window_end / r.step_end


def _active(faults: list[FaultSpec], l: int, d: Diagnosis) -> bool:
    """Whether filter l had a fault acting during window d."""
    return any(
        f.target == l and f.start <= d.window_end and (f.end is None or f.end > d.window_start)
        for f in faults
    )


def _describe(e: Expectation) -> str:
    parts: list[str] = [e.kind]
    if e.filter is not None:
        parts.append(f"filter {e.filter}")
    if e.param is not None:
        parts.append(e.param)
    if e.test is not None:
        parts.append(e.test)
    if e.kind in ("isolated", "recovered", "raised"):
        parts.append(f"within {e.within} window(s)")
    if e.kind == "false_alarms":
        parts.append(f"at most {e.at_most}")
    if e.change is not None:
        parts.append(f"> {100 * e.change:g} %")
    return " ".join(parts)


def evaluate(sc: Scenario, reports: list[Diagnosis]) -> list[Check]:
    """Each expectation of ``sc`` against the windows of the run (any order)."""
    rs = sorted(reports, key=lambda r: r.window_index)
    out = []
    for e in sc.expect:
        out.append(Check(_describe(e), *_check(sc, e, rs)))
    return out


def _check(sc: Scenario, e: Expectation, rs: list[Diagnosis]) -> tuple[bool, str]:
    if not rs:
        return False, "no window was tested"
    faults = sc.faults
    if e.kind in ("isolated", "recovered", "raised"):
        mine = sorted((f for f in faults if f.target == e.filter), key=lambda f: f.start)
        if not mine:
            return False, f"the scenario has no fault in filter {e.filter}"
        f = mine[0]
        if e.kind == "raised":
            after = [r for r in rs if r.window_end > f.start][: e.within]
            hit = next((i for i, r in enumerate(after) if e.test in r.raised_by), None)
            if hit is None:
                return (
                    False,
                    f"not raised in {len(after)} window(s): {[r.raised_by for r in after]}",
                )
            return True, f"raised in window {hit + 1} after onset: {after[hit].summary}"
        if e.kind == "isolated":
            after = [r for r in rs if r.window_end > f.start][: e.within]
            hit = next((i for i, r in enumerate(after) if e.filter in r.isolated), None)
            if hit is None:
                seen = [r.isolated for r in after]
                return False, f"not isolated in the {len(after)} window(s) after onset: {seen}"
            r = after[hit]
            return True, (
                f"isolated in window {hit + 1} after onset "
                f"({r.window_end - f.start:.0f} s after it; by {', '.join(r.raised_by)})"
            )
        if f.end is None:
            return False, f"the fault in filter {e.filter} is never repaired"
        after = [r for r in rs if r.window_start >= f.end][: e.within]
        hit = next(
            (i for i, r in enumerate(after) if r.status.get(str(e.filter)) == "healthy"), None
        )
        if hit is None:
            return False, f"still {[r.status.get(str(e.filter)) for r in after]} after repair"
        return True, f"healthy in window {hit + 1} after the repair"
    if e.kind == "no_alarm_before_onset":
        onset = min((f.start for f in faults), default=float("inf"))
        before = [r for r in rs if r.window_end < onset]
        bad = [r.window_index for r in before if r.alarm]
        if not before:
            return False, "no window ended before the onset"
        return not bad, f"{len(before)} window(s) before onset, alarms in {bad or 'none'}"
    if e.kind == "false_alarms":
        false = [
            r.window_index
            for r in rs
            if r.alarm
            and (
                any(not _active(faults, l, r) for l in r.isolated)
                or (not r.isolated and not any(_active(faults, f.target, r) for f in faults))
            )
        ]
        return len(false) <= e.at_most, f"{len(false)} false alarm(s) in {len(rs)} windows"
    if e.kind == "not_isolated":
        hits = [r.window_index for r in rs if e.filter in r.isolated]
        return not hits, f"isolated in windows {hits}" if hits else f"never isolated ({len(rs)})"
    if e.kind == "unrevealable":
        said = [r.window_index for r in rs if _unrevealable(r.summary, str(e.param))]
        if said:
            return True, f"said in {len(said)} of {len(rs)} windows"
        return False, "no window says it (run the service with physical = true)"
    assert e.change is not None and e.param is not None
    detectable = [p.detectable for r in rs for p in r.physical if p.param == e.param]
    if not detectable:
        return False, "no physical-parameter results (run the service with physical = true)"
    best = min(detectable)
    return best > e.change, f"smallest detectable {e.param} change {100 * best:.2f} %"


def _unrevealable(summary: str, param: str) -> bool:
    m = re.search(r"cannot reveal changes of ([^;]*) under", summary)
    return m is not None and param in [p.strip() for p in m.group(1).split(",")]


# ---------------------------------------------------------------- running
@dataclass
class Outcome:
    file: str
    name: str
    passed: bool
    checks: list[Check]
    windows: int
    wall_s: float
    error: str | None = None

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["checks"] = [asdict(c) for c in self.checks]
        return d


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _service_args(opts: dict[str, Any]) -> list[str]:
    out: list[str] = []
    for k, v in opts.items():
        flag = "--" + k.replace("_", "-")
        if v is True:
            out.append(flag)
        elif v is False or v is None:
            continue
        else:
            out += [flag, ",".join(map(str, v)) if isinstance(v, list) else str(v)]
    return out


def _sim_args(sc: Scenario, endpoint: str) -> list[str]:
    f = sc.fleet
    args = ["--fleet", f.fleet, "--ships", str(f.ships), "--grid", f.grid, "--path", f.path,
            "--vessel", f.vessel,
            "--seed", str(f.seed), "--local-filter", f.local_filter, "--speed", str(f.speed),
            "--steps", str(f.steps), "--zenoh-connect", endpoint]  # fmt: skip
    if f.shared_sensors:
        args.append("--shared-sensors")
    for x in sc.faults:
        args += ["--fault", x.spec]
    return args


def _collect(
    c: FdiClient, fleet: str, after_index: int, until_step: int, timeout: float
) -> list[Diagnosis]:
    """The run's reports (window index > ``after_index``) once the service has processed
    step ``until_step`` (or after ``timeout`` [s])."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            info = next((f for f in c.fleets() if f.fleet == fleet), None)
        except FdiError:
            info = None
        if info is not None and info.last_step >= until_step:
            break
        time.sleep(0.3)
    return [r for r in c.reports(fleet, limit=10_000) if r.window_index > after_index]


def run_local(
    sc: Scenario, *, timeout: float = 600.0, log_dir: Path | None = None
) -> list[Diagnosis]:
    """Start service and simulator for ``sc`` on free loopback ports; the run's reports."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with tempfile.TemporaryDirectory() as tmp:
        logs = log_dir or Path(tmp)
        hp, zp = _free_port(), _free_port()
        endpoint = f"tcp/127.0.0.1:{zp}"
        svc_cmd = [sys.executable, "-m", "fdi_service", "--fleet", sc.fleet.fleet, "--db",
                   f"{tmp}/scenario.sqlite", "--http", f"127.0.0.1:{hp}", "--zenoh-listen",
                   endpoint, *_service_args(sc.service)]  # fmt: skip
        with open(logs / "scenario-service.log", "w") as svc_log:
            svc = subprocess.Popen(svc_cmd, stdout=svc_log, stderr=subprocess.STDOUT, env=env)
        try:
            with FdiClient(f"http://127.0.0.1:{hp}", timeout=5.0) as c:
                t0 = time.monotonic()
                while True:
                    try:
                        c.health()
                        break
                    except FdiError:
                        if svc.poll() is not None or time.monotonic() - t0 > 30:
                            raise RuntimeError("the service did not start") from None
                        time.sleep(0.2)
                sim_cmd = [sys.executable, "-m", "vessel_sim", "run", *_sim_args(sc, endpoint)]
                with open(logs / "scenario-sim.log", "w") as sim_log:
                    sim = subprocess.run(
                        sim_cmd, stdout=sim_log, stderr=subprocess.STDOUT, env=env,
                        timeout=timeout,
                    )  # fmt: skip
                if sim.returncode != 0:
                    raise RuntimeError(f"the simulator failed ({sim.returncode})")
                return _collect(c, sc.fleet.fleet, -1, sc.fleet.steps - 1, 120.0)
        finally:
            svc.terminate()
            try:
                svc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                svc.kill()


def run_attached(
    sc: Scenario, api: str, connect: list[str], *, timeout: float = 3600.0
) -> list[Diagnosis]:
    """Inject ``sc``'s faults into a running simulator over Zenoh and read a running
    service's reports until simulated time ``fleet.steps`` (Ts = 1 s)."""
    import zenoh

    with FdiClient(api, token=read_token()) as c:
        before = c.reports(sc.fleet.fleet, limit=1)
        last = before[0].window_index if before else -1
        with zenoh.open(zenoh_config(connect=connect)) as s:
            for f in sc.faults:
                cmd = f.command(sc.fleet.fleet)
                try:
                    ack = inject(s, cmd)
                except NoSimulator as exc:
                    raise RuntimeError(str(exc)) from None
                if not ack.accepted:
                    raise RuntimeError(f"fault {cmd.model_dump()} rejected: {ack.message}")
        return _collect(c, sc.fleet.fleet, last, sc.fleet.steps - 1, timeout)


def run(
    files: list[str],
    *,
    api: str | None = None,
    connect: list[str] | None = None,
    report: Path | None = None,
    out: Any = sys.stdout,
) -> int:
    """Run scenario files, print a table per scenario, write the JSON report; exit code."""
    outcomes: list[Outcome] = []
    for file in files:
        t0 = time.monotonic()
        try:
            sc = load(file)
        except ScenarioError as exc:
            outcomes.append(Outcome(file, "?", False, [], 0, 0.0, str(exc)))
            print(f"FAIL {file}: {exc}", file=out)
            continue
        try:
            reports = run_local(sc) if api is None else run_attached(sc, api, connect or [])
            checks = evaluate(sc, reports)
            err = None
        except (RuntimeError, FdiError, subprocess.TimeoutExpired) as exc:
            reports, checks, err = [], [], f"{type(exc).__name__}: {exc}"
        ok = err is None and all(c.passed for c in checks)
        o = Outcome(file, sc.name, ok, checks, len(reports), time.monotonic() - t0, err)
        outcomes.append(o)
        print(f"{'PASS' if ok else 'FAIL'} {sc.name}  ({file}; {o.windows} windows, "
              f"{o.wall_s:.0f} s)", file=out)  # fmt: skip
        if err:
            print(f"     error: {err}", file=out)
        for c in checks:
            print(f"  {'ok  ' if c.passed else 'FAIL'}  {c.expectation:<44} {c.measured}", file=out)
    if report is not None:
        report.write_text(json.dumps([o.as_dict() for o in outcomes], indent=2) + "\n")
    return 0 if outcomes and all(o.passed for o in outcomes) else 1
