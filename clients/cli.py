"""``fdi``: command-line client of fleet-fdi, and ``fdi demo``, the main job in one command.

Commands: ``health``, ``filters``, ``diagnosis``, ``reports``, ``inject``, ``demo``.
Common flags: ``--fleet``, ``--api``, ``--zenoh-connect``, ``--zenoh-listen``, ``--json``.
Exit codes: 0 success, 1 an error or (``filters --check``) a faulty filter, 2 bad usage.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import httpx

from fdi_service.schema import PHYSICAL_PARAMETERS, Diagnosis, FaultCommand
from fdi_service.zenoh_config import (
    DEFAULT_ENDPOINT,
    add_zenoh_arguments,
    default_endpoints,
    zenoh_config,
)

from .api_client import DEFAULT_API, ApiError, FdiClient
from .faults import NoSimulator, inject


def _common() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--fleet", default="default", help="fleet id (default: default)")
    p.add_argument("--api", default=DEFAULT_API, help=f"service URL (default {DEFAULT_API})")
    add_zenoh_arguments(p, role="client")
    p.add_argument("--json", action="store_true", help="print JSON")
    return p


def parser() -> argparse.ArgumentParser:
    common = _common()
    p = argparse.ArgumentParser(prog="fdi", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("health", parents=[common], help="service status and ingest counters")
    f = sub.add_parser("filters", parents=[common], help="filter health")
    f.add_argument("--check", action="store_true", help="exit 1 if any filter is faulty")
    sub.add_parser("diagnosis", parents=[common], help="the latest window's diagnosis")
    r = sub.add_parser("reports", parents=[common], help="window history")
    r.add_argument("--limit", type=int, default=20)
    r.add_argument("--since", type=float, default=None, help="windows ending after [s]")
    i = sub.add_parser("inject", parents=[common], help="inject a fault into a local filter")
    i.add_argument("--filter", type=int, required=True, help="filter id")
    i.add_argument("--param", choices=PHYSICAL_PARAMETERS, required=True)
    i.add_argument("--change", required=True, help="relative change, e.g. 0.5%% or 0.005")
    i.add_argument("--at", type=float, default=None, help="start [simulated s] (default now)")
    i.add_argument("--end", type=float, default=None, help="repair time [simulated s]")
    i.add_argument("--timeout", type=float, default=5.0)
    d = sub.add_parser("demo", parents=[common], help="service + simulator + a fault, end to end")
    d.add_argument("--ships", type=int, default=8)
    d.add_argument("--path", default="eight", choices=["circle", "eight", "complex"])
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--http", default="127.0.0.1:8000", metavar="HOST:PORT")
    d.add_argument("--db", default="data/demo.sqlite")
    d.add_argument("--fault-filter", type=int, default=2)
    d.add_argument("--fault-param", choices=PHYSICAL_PARAMETERS, default="d11")
    d.add_argument("--fault-change", default="1%")
    d.add_argument("--speed", type=float, default=0.0, help="simulator real-time factor")
    d.add_argument(
        "--no-physical",
        action="store_true",
        help="do not run the physical-parameter test in the service",
    )
    d.add_argument("--deadline", type=float, default=170.0, help="give up after [s] wall time")
    d.add_argument(
        "--exit-after-diagnosis",
        action="store_true",
        help="exit 0 once the injected filter is isolated (1 at the deadline)",
    )
    return p


def _print_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, default=str))


def _fmt_test(t: dict[str, Any] | None) -> str:
    if not t:
        return "-"
    mark = "!" if t["exceeded"] else " "
    return f"{t['statistic']:8.1f}/{t['threshold']:6.1f}{mark}"


def print_diagnosis(d: Diagnosis) -> None:
    g = d.global_
    print(
        f"fleet {d.fleet}  window {d.window_index}  [{d.window_start:.0f} s, "
        f"{d.window_end:.0f} s]  N={d.n_samples}  alarm={'YES' if d.alarm else 'no'}"
    )
    print(
        f"  fused global chi2: {g.statistic:.1f} (dof {g.dof}, threshold {g.threshold:.1f}, "
        f"p={g.p_value:.3g})"
    )
    print(f"  {d.summary}")
    for p in sorted((p for p in d.physical if p.exceeded), key=lambda p: -p.statistic)[:5]:
        print(
            f"  physical: filter {p.filter_id} {p.param} {100 * p.delta:+.2f} % "
            f"(±{100 * p.delta_ci:.2f} %), t = {p.statistic:.1f} > {p.threshold:.1f}"
        )
    print(f"  {'filter':>6} {'status':>11} {'bank':>16} {'sensitivity':>16} {'min-max':>16}")
    for l_str, status in d.status.items():
        l = int(l_str)
        row = [
            next((r.model_dump() for r in res if r.filter_id == l), None)
            for res in (d.bank, d.sensitivity, d.minmax)
        ]
        print(f"  {l:>6} {status:>11} " + " ".join(f"{_fmt_test(t):>16}" for t in row))


# ------------------------------------------------------------------ commands
def cmd_health(a: argparse.Namespace, c: FdiClient) -> int:
    h = c.health()
    if a.json:
        _print_json(h)
    else:
        ing = h["ingest"]
        print(f"status {h['status']}  uptime {h['uptime_s']:.0f} s  fleets {h['fleets']}")
        print(
            f"received {ing['received']}  processed {ing['processed']}  "
            f"dropped {ing['dropped_total']} {ing['dropped']}  queue {ing['queue_depth']}"
        )
    return 0


def cmd_filters(a: argparse.Namespace, c: FdiClient) -> int:
    rows = c.filters(a.fleet)
    if a.json:
        _print_json(rows)
    else:
        print(f"{'filter':>6} {'status':>11} {'centre [m]':>20} {'bank':>16}")
        for r in rows:
            centre = f"({r['cell_centre'][0]:.0f}, {r['cell_centre'][1]:.0f})"
            print(f"{r['filter_id']:>6} {r['status']:>11} {centre:>20} {_fmt_test(r['bank']):>16}")
    return 1 if a.check and any(r["status"] == "faulty" for r in rows) else 0


def cmd_diagnosis(a: argparse.Namespace, c: FdiClient) -> int:
    d = c.diagnosis(a.fleet)
    if a.json:
        _print_json(d.model_dump(by_alias=True))
    else:
        print_diagnosis(d)
    return 0


def cmd_reports(a: argparse.Namespace, c: FdiClient) -> int:
    rows = c.reports(a.fleet, limit=a.limit, since=a.since)
    if a.json:
        _print_json([r.model_dump(by_alias=True) for r in rows])
    else:
        for d in reversed(rows):
            print(
                f"window {d.window_index:>4} [{d.window_start:>7.0f}, {d.window_end:>7.0f}] s  "
                f"alarm={'YES' if d.alarm else 'no ':3}  isolated={d.isolated}  "
                f"raised_by={d.raised_by}"
            )
    return 0


def _fault(a: argparse.Namespace, filter_id: int, param: str, change: str) -> FaultCommand:
    from vessel_sim.faults import parse_change

    return FaultCommand(
        fleet=a.fleet,
        filter_id=filter_id,
        param=param,
        change=parse_change(change),
        at=getattr(a, "at", None),
        end=getattr(a, "end", None),
    )


def _session(a: argparse.Namespace) -> Any:
    import zenoh

    listen, connect, file = default_endpoints(a, role="client")
    return zenoh.open(
        zenoh_config(
            listen=listen, connect=connect, file=file, mode=None if file is not None else "peer"
        )
    )


def cmd_inject(a: argparse.Namespace) -> int:
    try:
        cmd = _fault(a, a.filter, a.param, a.change)
    except ValueError as exc:
        print(f"fdi inject: {exc}", file=sys.stderr)
        return 2
    with _session(a) as s:
        try:
            ack = inject(s, cmd, timeout=a.timeout)
        except NoSimulator as exc:
            print(f"fdi inject: {exc}", file=sys.stderr)
            return 1
    if a.json:
        _print_json(ack.model_dump())
    else:
        print(("accepted: " if ack.accepted else "rejected: ") + ack.message)
    return 0 if ack.accepted else 1


# ------------------------------------------------------------------ demo
def cmd_demo(a: argparse.Namespace) -> int:
    """Start service and simulator, inject a fault after calibration, wait for isolation."""
    t_start = time.monotonic()
    host, _, port = a.http.rpartition(":")
    api = f"http://{host}:{port}"
    endpoint = a.zenoh_listen[0] if a.zenoh_listen else DEFAULT_ENDPOINT
    db = Path(a.db)
    db.parent.mkdir(parents=True, exist_ok=True)
    for suffix in ("", "-wal", "-shm"):
        Path(str(db) + suffix).unlink(missing_ok=True)
    logs = db.parent
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    svc_cmd = [
        sys.executable,
        "-m",
        "fdi_service",
        "--fleet",
        a.fleet,
        "--db",
        str(db),
        "--http",
        a.http,
        "--zenoh-listen",
        endpoint,
    ]
    if not a.no_physical:
        svc_cmd.append("--physical")
    sim_cmd = [
        sys.executable,
        "-m",
        "vessel_sim",
        "run",
        "--fleet",
        a.fleet,
        "--ships",
        str(a.ships),
        "--path",
        a.path,
        "--seed",
        str(a.seed),
        "--speed",
        str(a.speed),
        "--steps",
        "100000",
        "--zenoh-connect",
        endpoint,
    ]
    print(f"fleet-fdi demo: {a.ships} ships on a {a.path}, 2x2 grid of local Kalman filters")
    print(f"  service : {' '.join(svc_cmd[1:])}  (log {logs / 'demo-service.log'})")
    with open(logs / "demo-service.log", "w") as svc_log:
        svc = subprocess.Popen(svc_cmd, stdout=svc_log, stderr=subprocess.STDOUT, env=env)
    sim: subprocess.Popen[bytes] | None = None
    try:
        with FdiClient(api, timeout=2.0) as c:
            while True:
                try:
                    c.health()
                    break
                except (ApiError, httpx.HTTPError):
                    if svc.poll() is not None or time.monotonic() - t_start > 30:
                        print("the service did not start; see its log", file=sys.stderr)
                        return 1
                    time.sleep(0.2)
            print(f"  API     : {api}/api/v1/health  (docs {api}/docs)")
            print(f"  simulator: {' '.join(sim_cmd[1:])}")
            with open(logs / "demo-sim.log", "w") as sim_log:
                sim = subprocess.Popen(sim_cmd, stdout=sim_log, stderr=subprocess.STDOUT, env=env)
            return _demo_loop(a, c, api, t_start, endpoint)
    finally:
        for proc in (sim, svc):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()


def _demo_loop(a: argparse.Namespace, c: FdiClient, api: str, t_start: float, endpoint: str) -> int:
    import zenoh

    injected_at: float | None = None
    last_state, last_window = "", -1
    with zenoh.open(zenoh_config(connect=[endpoint])) as session:
        while time.monotonic() - t_start < a.deadline:
            time.sleep(0.25)
            try:
                info = next((f for f in c.fleets() if f["fleet"] == a.fleet), None)
            except (ApiError, httpx.HTTPError):
                continue
            if info is None:
                continue
            if info["state"] != last_state:
                last_state = info["state"]
                print(f"[{time.monotonic() - t_start:5.1f} s] fleet {a.fleet}: {last_state}")
            if last_state != "monitoring":
                continue
            if injected_at is None:
                cal = c.calibration(a.fleet)
                print(
                    f"  calibrated on steps {cal['reference_steps']}: fused p={cal['p_fused']}, "
                    f"lag depth {cal['lag_depth_fused']}; bank p={cal['p_bank']}"
                )
                try:
                    ack = inject(session, _fault(a, a.fault_filter, a.fault_param, a.fault_change))
                except NoSimulator as exc:
                    print(f"  {exc}")
                    continue
                print(f"  injected: {ack.message}")
                if not ack.accepted:
                    return 1
                injected_at = float(ack.start_step or 0)
            try:
                d = c.diagnosis(a.fleet)
            except (ApiError, httpx.HTTPError):
                continue
            if d.window_index == last_window:
                continue
            last_window = d.window_index
            print(
                f"[{time.monotonic() - t_start:5.1f} s] window {d.window_index} "
                f"[{d.window_start:.0f}-{d.window_end:.0f} s]: {d.summary}"
            )
            if d.window_start >= injected_at and a.fault_filter in d.isolated[:1]:
                print()
                print_diagnosis(d)
                print(
                    f"\nfilter {a.fault_filter} isolated "
                    f"{d.window_end - injected_at:.0f} simulated s after the fault; "
                    f"API at {api}/api/v1/fleets/{a.fleet}/diagnosis"
                )
                if a.exit_after_diagnosis:
                    return 0
                print("running on; Ctrl-C to stop")
                a.exit_after_diagnosis = False
                a.deadline = float("inf")
                injected_at = float("inf")
    print(
        f"deadline of {a.deadline:.0f} s passed before filter {a.fault_filter} was isolated",
        file=sys.stderr,
    )
    return 1


def main(argv: Sequence[str] | None = None) -> int:
    a = parser().parse_args(argv)
    try:
        if a.command == "inject":
            return cmd_inject(a)
        if a.command == "demo":
            return cmd_demo(a)
        with FdiClient(a.api) as c:
            return {
                "health": cmd_health,
                "filters": cmd_filters,
                "diagnosis": cmd_diagnosis,
                "reports": cmd_reports,
            }[a.command](a, c)
    except ApiError as exc:
        print(f"fdi {a.command}: {exc}", file=sys.stderr)
        return 1
    except httpx.HTTPError as exc:
        print(f"fdi {a.command}: cannot reach {a.api}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
