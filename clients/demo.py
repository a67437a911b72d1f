"""``fdi demo``: the main job in one command -- service and simulator as processes on loopback,
a fault injected over Zenoh once the fleet is calibrated, and the diagnosis that isolates it."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from fdi_service.schema import PHYSICAL_PARAMETERS, FaultCommand, FleetInfo
from fdi_service.zenoh_config import DEFAULT_ENDPOINT, zenoh_config

from .api_client import FdiClient, FdiError
from .display import print_diagnosis
from .faults import NoSimulator, fault_command, inject

__all__ = ["add_parser", "cmd_demo"]


def add_parser(sub: Any, common: argparse.ArgumentParser) -> None:
    """The ``demo`` subcommand and its flags."""
    d = sub.add_parser("demo", parents=[common], help="service + simulator + a fault, end to end")
    d.add_argument("--ships", type=int, default=8)
    d.add_argument(
        "--vessels",
        choices=["ships", "mixed"],
        default="ships",
        help="fleet composition preset: ships only, or mixed: the ships plus 4 hovercraft "
        "(flatness control) and 4 USVs (H-infinity control), 12 local filters "
        "(--fleet stays the fleet id)",
    )
    d.add_argument("--path", default="eight", choices=["circle", "eight", "complex"])
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--http", default="127.0.0.1:8000", metavar="HOST:PORT")
    d.add_argument("--db", default="data/demo.sqlite")
    d.add_argument("--fault-filter", type=int, default=2)
    d.add_argument("--fault-param", choices=PHYSICAL_PARAMETERS, default="d11")
    d.add_argument("--fault-change", default="1%")
    d.add_argument(
        "--fault",
        default=None,
        metavar="SPEC",
        help="the fault to inject after calibration, in place of --fault-filter/-param/-change: "
        "filter=2,param=d11,change=1%%, filter=2,kind=q_scale,change=10 (the service then runs "
        "its tuning test) or sensor=2,kind=bias_x,change=5 (cell 2's sensor, seen by filter 2)",
    )
    d.add_argument("--speed", type=float, default=0.0, help="simulator real-time factor")
    d.add_argument(
        "--no-physical",
        action="store_true",
        help="do not run the physical-parameter test in the service",
    )
    d.add_argument("--deadline", type=float, default=170.0, help="give up after [s] wall time")
    d.add_argument(
        "--replay",
        nargs="?",
        const="",
        default=None,
        metavar="FILE",
        help="run the chain on recorded AIS traffic instead of the simulator: FILE, or the "
        "packaged Solent sample if none is given (fleet-sim replay; CV trackers, 10 s cycle)",
    )
    d.add_argument(
        "--replay-fault",
        default=None,
        metavar="SPEC",
        help="with --replay: a tracker or sensor fault (fleet-sim replay --fault), e.g. "
        "filter=2,kind=q_scale,change=10,at=2400 or sensor=0,kind=dropout,change=0.5",
    )
    d.add_argument(
        "--exit-after-diagnosis",
        action="store_true",
        help="exit 0 once the injected filter is isolated (1 at the deadline)",
    )


def _demo_fault(a: argparse.Namespace) -> FaultCommand:
    """The simulator demo's fault: ``--fault``, else --fault-filter/-param/-change."""
    if a.fault:
        return FaultCommand.from_spec(a.fault, a.fleet)
    return fault_command(a.fleet, a.fault_filter, a.fault_param, a.fault_change)


def _commands(a: argparse.Namespace, endpoint: str, db: Path) -> tuple[list[str], list[str]]:
    """The service's and the simulator's command lines."""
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
    kind = _demo_fault(a).kind if a.replay is None else "param"
    if kind in ("q_scale", "r_scale"):
        svc_cmd += ["--tuning", "on"]  # the ship fleet's tuning test names Q and R faults
    elif kind != "param":
        svc_cmd += ["--sensor-test", "on"]  # and its sensor test a cell sensor's bias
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
        "--vessels",
        a.vessels,
    ]
    if a.replay is not None:
        sim_cmd = [sys.executable, "-m", "vessel_sim", "replay"]
        sim_cmd += [a.replay] if a.replay else []
        sim_cmd += ["--fleet", a.fleet, "--speed", str(a.speed), "--zenoh-connect", endpoint]
        sim_cmd += ["--fault", a.replay_fault] if a.replay_fault else []
    return svc_cmd, sim_cmd


def cmd_demo(a: argparse.Namespace) -> int:
    """Start service and simulator, inject a fault after calibration, wait for isolation."""
    if a.replay is None:
        try:
            _demo_fault(a)
        except ValueError as exc:
            print(f"fdi demo: bad --fault: {exc}", file=sys.stderr)
            return 2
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
    svc_cmd, sim_cmd = _commands(a, endpoint, db)
    if a.replay is not None:
        print(
            f"fleet-fdi demo: recorded AIS traffic ({a.replay or 'the packaged Solent sample'}) "
            "through a grid of CV trackers"
        )
    elif a.vessels == "mixed":
        print(
            f"fleet-fdi demo: {a.ships} ships, 4 hovercraft and 4 USVs on a {a.path}, 2x2 grid"
            " of local Kalman filters per vessel class (12 filters)"
        )
    else:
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
                except FdiError:
                    if svc.poll() is not None or time.monotonic() - t_start > 30:
                        print("the service did not start; see its log", file=sys.stderr)
                        return 1
                    time.sleep(0.2)
            print(f"  API     : {api}/api/v1/health  (docs {api}/docs)")
            print(f"  simulator: {' '.join(sim_cmd[1:])}")
            with open(logs / "demo-sim.log", "w") as sim_log:
                sim = subprocess.Popen(sim_cmd, stdout=sim_log, stderr=subprocess.STDOUT, env=env)
            if a.replay is not None:
                return _replay_loop(a, c, api, t_start, sim)
            return _demo_loop(a, c, api, t_start, endpoint)
    finally:
        for proc in (sim, svc):
            if proc is not None and proc.poll() is None:
                proc.terminate()
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    proc.kill()


def _fleet_info(c: FdiClient, fleet: str) -> FleetInfo | None:
    """The fleet's entry of ``/fleets`` (None while it is unknown or the API does not answer)."""
    try:
        return next((f for f in c.fleets() if f.fleet == fleet), None)
    except FdiError:
        return None


def _service_idle(c: FdiClient) -> bool:
    """True when the service's queue is empty and every message it received has been
    processed or dropped (the worker pops a batch before it processes it, so an empty queue
    alone does not say the last window is written)."""
    try:
        ing = c.health().ingest
    except FdiError:
        return False
    return ing.queue_depth == 0 and ing.processed + ing.dropped_total >= ing.received


def _replay_loop(
    a: argparse.Namespace, c: FdiClient, api: str, t_start: float, sim: subprocess.Popen[bytes]
) -> int:
    """Follow a replay: the fleet's state, then every window, until the replay has ended and
    the service has tested what it sent. 0 if windows were tested (with --exit-after-diagnosis
    and a --replay-fault: if the faulty filter was isolated), 1 otherwise."""
    last_state, last_window, windows, quiet = "", -1, 0, 0
    fault_filter = None
    if a.replay_fault:  # a filter's fault names the filter to isolate; a sensor's does not
        spec = dict(kv.split("=", 1) for kv in a.replay_fault.split(",") if "=" in kv)
        fault_filter = int(spec["filter"]) if spec.get("filter", "").isdigit() else None
    isolated = False
    while time.monotonic() - t_start < a.deadline:
        time.sleep(0.25)
        info = _fleet_info(c, a.fleet)
        if info is None:
            continue
        if info.state != last_state:
            last_state = info.state
            print(f"[{time.monotonic() - t_start:5.1f} s] fleet {a.fleet}: {last_state}")
            if last_state == "monitoring":
                cal = c.calibration(a.fleet)
                print(f"  calibrated on cycles {list(cal.reference_steps)}: bank p={cal.p_bank}")
                for line in cal.dropped:
                    print(f"  not identifiable, dropped: {line}")
                for l, why in cal.unmonitored.items():
                    print(f"  filter {l} unmonitored: {why}")
            elif last_state == "calibration_failed":
                print(f"  {info.calibration_error}")
        if info.windows > windows:
            # every window since the last poll (several may close between two polls)
            for d in reversed(c.reports(a.fleet, limit=info.windows - windows)):
                if d.window_index <= last_window:
                    continue
                last_window = d.window_index
                print(
                    f"[{time.monotonic() - t_start:5.1f} s] window {d.window_index} "
                    f"[{d.window_start:.0f}-{d.window_end:.0f} s]: {d.summary}"
                )
                isolated |= fault_filter is not None and fault_filter in d.isolated[:1]
            windows = info.windows
        if sim.poll() is not None:
            # the replay has ended: wait until the service has taken every message it
            # received (a fixed pause misses windows on a loaded machine), then one more poll
            # so that the windows of the last batches are printed
            quiet = quiet + 1 if _service_idle(c) else 0
            if quiet > 2:
                break
    print(
        f"\nreplay done: {windows} windows tested; API at {api}/api/v1/fleets/{a.fleet}"
        "/diagnosis. On the packaged sample no fault-free window alarms and a mistuned "
        "tracker is found in every window after its onset, its noise (Q or R) named with its "
        "factor (docs/real-traffic.md, 'What it measures')."
    )
    if a.exit_after_diagnosis and fault_filter is not None:
        return 0 if isolated else 1
    return 0 if windows > 0 else 1


def _demo_loop(a: argparse.Namespace, c: FdiClient, api: str, t_start: float, endpoint: str) -> int:
    import zenoh

    injected_at: float | None = None
    last_state, last_window = "", -1
    cmd = _demo_fault(a)
    # the filter to isolate: the faulty one, or the one that uses the faulty sensor (each
    # cell's filter has its own sensor in the demo)
    target = cmd.filter_id if cmd.filter_id is not None else cmd.sensor_id
    with zenoh.open(zenoh_config(connect=[endpoint])) as session:
        while time.monotonic() - t_start < a.deadline:
            time.sleep(0.25)
            info = _fleet_info(c, a.fleet)
            if info is None:
                continue
            if info.state != last_state:
                last_state = info.state
                print(f"[{time.monotonic() - t_start:5.1f} s] fleet {a.fleet}: {last_state}")
            if last_state != "monitoring":
                continue
            if injected_at is None:
                cal = c.calibration(a.fleet)
                print(
                    f"  calibrated on steps {list(cal.reference_steps)}: fused p={cal.p_fused}, "
                    f"lag depth {cal.lag_depth_fused}; bank p={cal.p_bank}"
                )
                try:
                    ack = inject(session, cmd)
                except NoSimulator as exc:
                    print(f"  {exc}")
                    continue
                print(f"  injected: {ack.message}")
                if not ack.accepted:
                    return 1
                injected_at = float(ack.start_step or 0)
            try:
                d = c.diagnosis(a.fleet)
            except FdiError:
                continue
            if d.window_index == last_window:
                continue
            last_window = d.window_index
            print(
                f"[{time.monotonic() - t_start:5.1f} s] window {d.window_index} "
                f"[{d.window_start:.0f}-{d.window_end:.0f} s]: {d.summary}"
            )
            if d.window_start >= injected_at and target in d.isolated[:1]:
                print()
                print_diagnosis(d)
                print(
                    f"\nfilter {target} isolated "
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
        f"deadline of {a.deadline:.0f} s passed before filter {target} was isolated",
        file=sys.stderr,
    )
    return 1
