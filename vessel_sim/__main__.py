"""``fleet-sim``: the fleet simulator (ships, grid of local filters, faults) on Zenoh."""

from __future__ import annotations

import os

# Small stacked matrices: BLAS threads only contend on a 2-core machine (STYLE: 3-30x slower).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Any

from fdi_service.schema import MAX_SLICES, check_fleet_name, check_slice_count
from fdi_service.zenoh_config import add_zenoh_arguments, default_endpoints, zenoh_config

from .faults import fault_command
from .fleet import Fleet, FleetConfig
from .mixed import MixedConfig, MixedFleet
from .references import PATHS

#: the most ships ``fleet-sim run`` simulates: each costs ~3 kB of state and buffers (a
#: million took 3 GB before the first step); 20,000 is twice a busy coastline's traffic
MAX_SHIPS = 20_000

log = logging.getLogger("vessel_sim")


def parse_grid(text: str) -> tuple[int, int]:
    try:
        r, c = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--grid wants RxC, e.g. 2x2, got {text!r}") from None
    if not (1 <= r <= 64 and 1 <= c <= 64):
        raise argparse.ArgumentTypeError("grid rows and columns must be in 1..64")
    return r, c


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fleet-sim", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="simulate a fleet and publish it on Zenoh")
    _fleet_arguments(r)
    _run_arguments(r)
    _replay_parser(sub)
    _plot_parser(sub)
    return p


def _replay_parser(sub: Any) -> None:
    """The ``replay`` subcommand: recorded AIS traffic through a grid of trackers."""
    from .ais import FORMATS

    rp = sub.add_parser(
        "replay",
        help="replay recorded AIS reports through a grid of CV/CT trackers and publish them",
    )
    rp.add_argument(
        "file",
        nargs="?",
        default=None,
        help="AIS file (CSV, .gz too); default: the packaged Solent sample (MIT, Dstl)",
    )
    rp.add_argument("--format", choices=FORMATS, default="auto")
    rp.add_argument(
        "--columns",
        default=None,
        metavar="MAP",
        help="generic format: our name=your column, e.g. mmsi=id,time=ts,lat=y,lon=x",
    )
    rp.add_argument("--fleet", default="replay", help="fleet id")
    g = rp.add_mutually_exclusive_group()
    g.add_argument("--grid", type=parse_grid, default=None, metavar="RxC")
    g.add_argument(
        "--cells",
        choices=["auto"],
        default="auto",
        help="auto: cells of about 20 km over the traffic, 1-4 per side (default)",
    )
    rp.add_argument("--cycle", type=float, default=10.0, help="tracker cycle [s] (default 10)")
    rp.add_argument("--model", choices=["cv", "ct"], default="cv")
    rp.add_argument(
        "--accel-psd",
        type=float,
        default=0.01,
        help="white-acceleration intensity q of the trackers [m^2/s^3] (default 0.01)",
    )
    rp.add_argument(
        "--radar-noise",
        type=float,
        default=None,
        metavar="SIGMA",
        help="each cell sees its own noisy plot of each report (independent coastal radars, "
        "sigma [m]); default: every cell uses the AIS report (one shared sensor)",
    )
    rp.add_argument("--seed", type=int, default=0, help="seed of the radar noise")
    rp.add_argument(
        "--speed", type=float, default=0.0, help="real-time factor; 0 = as fast as possible"
    )
    rp.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="a tracker's model: filter=2,param=accel_psd|turn_psd|ts,change=x4|+30%%; its "
        "tuning: filter=2,kind=q_scale|r_scale,change=10; a sensor (sensor=0: the shared "
        "feed; with --radar-noise, cell C's radar): sensor=C,kind=bias_x|bias_y,change=M "
        "[m], kind=latency,change=S [s], kind=dropout,change=P [0-1]; each with at=S[,end=S] "
        "in seconds from the first report (repeatable)",
    )
    _session_arguments(rp)


def _shared_values(a: argparse.Namespace) -> list[str]:
    """What is wrong with ``--speed``, ``--fleet`` and ``--descriptor-every`` (both commands
    have them)."""
    bad = []
    if not (0 <= a.speed < float("inf")):
        bad.append(f"--speed must be >= 0 (0: as fast as possible), got {a.speed}")
    if a.descriptor_every < 1:
        bad.append(f"--descriptor-every must be >= 1, got {a.descriptor_every}")
    try:
        check_fleet_name(a.fleet)
    except ValueError as exc:
        bad.append(f"--fleet: {exc}")
    return bad


def _replay(a: argparse.Namespace) -> int:
    """Run ``fleet-sim replay`` (module docstring of vessel_sim.replay)."""
    from .ais import clean, read_reports
    from .bus import SimulatorBus
    from .replay import Replay, ReplayConfig, parse_replay_fault, sample_path

    bad = [
        f"{name} must be a positive number, got {v}"
        for name, v in (("--cycle", a.cycle), ("--accel-psd", a.accel_psd))
        if not (v > 0 and v < float("inf"))
    ]
    if a.radar_noise is not None and not (0 <= a.radar_noise < float("inf")):
        bad.append(f"--radar-noise must be >= 0, got {a.radar_noise}")
    bad += _shared_values(a)
    try:
        faults = [parse_replay_fault(s) for s in a.fault]
        columns = None
        if a.columns:
            columns = dict(kv.split("=", 1) for kv in a.columns.split(","))
        path = a.file or sample_path()
        reports = clean(read_reports(path, a.format, columns))
    except (ValueError, OSError) as exc:
        bad.append(str(exc))
    if bad:
        print(f"fleet-sim replay: {'; '.join(bad)}", file=sys.stderr)
        return 2
    cfg = ReplayConfig(
        fleet=a.fleet,
        grid=a.grid,
        cycle=a.cycle,
        model=a.model,
        radar_noise=a.radar_noise,
        accel_psd=a.accel_psd,
        seed=a.seed,
        faults=faults,
    )
    try:
        replay = Replay(reports, cfg)
    except ValueError as exc:
        print(f"fleet-sim replay: {exc}", file=sys.stderr)
        return 2
    summary = replay.summary()
    log.info(
        "read %d rows of %s: %d reports of %d vessels kept, dropped %s",
        summary["rows"],
        path,
        summary["reports"],
        summary["vessels"],
        summary["dropped"] or "none",
    )
    stop = _stop_on_sigterm()
    with SimulatorBus(
        _zenoh_conf(a),
        replay,
        publish_truth=False,
        slices=a.slices,
        descriptor_every=a.descriptor_every,
        fault_injection=fault_refusal(a),
    ) as bus:
        n = _publish(bus, a, replay.n_steps, stop, lambda: replay.k)
        log.info("replayed %d of %d cycles", n, replay.n_steps)
    return 0


def _zenoh_conf(a: argparse.Namespace) -> Any:
    """The session's configuration from the Zenoh flags (a peer on loopback by default)."""
    listen, connect, file = default_endpoints(a, role="client")
    return zenoh_config(
        listen=listen, connect=connect, file=file, mode=None if file is not None else "peer"
    )


def fault_refusal(a: argparse.Namespace) -> str | None:
    """Why this simulator refuses fault commands from other processes, or None.

    ``--fault-injection any`` takes them from every peer that reaches it; ``off`` from none;
    ``local`` (the default) only while every endpoint is on loopback and no configuration
    file is given -- a simulator that joins a network (a router, another host) does not let
    every peer there change its filters unless asked (``any``, e.g. with the secure profile,
    whose access control then decides who may). Faults given with ``--fault`` always apply.
    """
    if a.fault_injection == "any":
        return None
    if a.fault_injection == "off":
        return "this simulator runs with --fault-injection off"
    listen, connect, file = default_endpoints(a, role="client")
    if file is not None:
        return (
            "--fault-injection local and a --zenoh-config: the simulator may be reachable "
            "beyond this host (--fault-injection any takes commands from every peer)"
        )
    remote = [e for e in [*listen, *connect] if not _loopback(e)]
    if remote:
        return (
            f"--fault-injection local and endpoints beyond this host ({', '.join(remote)}); "
            "--fault-injection any takes commands from every peer"
        )
    return None


def _loopback(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (``tcp/127.0.0.1:7447``) is on loopback."""
    host = endpoint.split("/", 1)[-1].rsplit(":", 1)[0].strip("[]")
    return host in ("localhost", "::1") or host.startswith("127.")


def _stop_on_sigterm() -> threading.Event:
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    return stop


def _publish(bus: Any, a: argparse.Namespace, steps: int, stop: threading.Event, done: Any) -> int:
    """Wait for the monitor to subscribe, publish ``steps`` steps at ``--speed``, then keep
    the session open ``--linger`` seconds; the steps published (``done()`` after Ctrl-C)."""
    if not bus.wait_for_subscribers(a.wait_subscribers):
        log.warning(
            "no subscriber on every estimate key after %.0f s; running anyway",
            a.wait_subscribers,
        )
    try:
        n = int(bus.run(steps, speed=a.speed, stop=stop))
    except KeyboardInterrupt:
        n = int(done())
    if not stop.is_set():
        stop.wait(a.linger)
    return n


def _fleet_arguments(r: argparse.ArgumentParser) -> None:
    """What fleet ``run`` simulates: ships, grid, path, vessel, filters, sensors."""
    r.add_argument("--fleet", default="default", help="fleet id")
    r.add_argument("--ships", type=int, default=8, help="number of ships")
    r.add_argument(
        "--grid",
        type=parse_grid,
        default=(2, 2),
        metavar="RxC",
        help="grid of local filters (default 2x2)",
    )
    r.add_argument("--path", choices=PATHS, default="eight", help="reference trajectory")
    r.add_argument(
        "--vessel",
        choices=("supply", "cybership2"),
        default="supply",
        help="ship model: the 76 m supply vessel or the CyberShip II model ship (Froude-scaled "
        "setting: 15 m cells)",
    )
    r.add_argument("--seed", type=int, default=0)
    r.add_argument(
        "--actuators",
        action="store_true",
        help="drive the ships through the actuator model of Eq. 10.11 (two propellers, a bow "
        "thruster, two rudders; allocation and saturation)",
    )
    r.add_argument(
        "--local-filter",
        choices=("kf", "pf"),
        default="kf",
        help="the grid's local filters: Kalman (10.161-10.162) or particle filters "
        "(10.29-10.38, 1000 particles per filter and ship)",
    )
    r.add_argument(
        "--vessels",
        choices=("ships", "mixed"),
        default="ships",
        help="fleet composition: ships only, or mixed: the ships plus --hovercraft hovercraft "
        "(flatness control) and --usvs USVs (H-infinity control), each class with its own "
        "local filter per cell (filters C..2C-1 and 2C..3C-1)",
    )
    r.add_argument(
        "--hovercraft", type=int, default=4, help="hovercraft in a mixed fleet (default 4)"
    )
    r.add_argument("--usvs", type=int, default=4, help="USVs in a mixed fleet (default 4)")
    r.add_argument(
        "--shared-sensors",
        action="store_true",
        help="one sensor feeds every local filter (the chapter's setting); default: each "
        "cell has its own",
    )


def _run_arguments(r: argparse.ArgumentParser) -> None:
    """How ``run`` runs: pace, length, faults, Zenoh, truth, start and end."""
    r.add_argument(
        "--speed", type=float, default=1.0, help="real-time factor; 0 = as fast as possible"
    )
    r.add_argument("--steps", type=int, default=None, help="steps to run (default: forever)")
    r.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="filter=2,param=d11,change=0.5%%,at=1200[,end=T]; filter=2,kind=q_scale|r_scale,"
        "change=10 (a factor); sensor=C,kind=bias_x|bias_y|bias_psi|latency,change=X [m, rad, "
        "s] (at, end in simulated seconds; repeatable)",
    )
    r.add_argument("--no-truth", action="store_true", help="do not publish ground truth")
    _session_arguments(r)


def _slice_count(text: str) -> int:
    """``--slices``: an integer from 1 to MAX_SLICES."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    try:
        return check_slice_count(n)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _session_arguments(r: argparse.ArgumentParser) -> None:
    """The Zenoh session, the wait for the monitor and the linger of ``run`` and ``replay``,
    and who may send fault commands."""
    add_zenoh_arguments(r, role="client")
    r.add_argument(
        "--fault-injection",
        choices=("off", "local", "any"),
        default="local",
        help="who may send fault commands over Zenoh (fdi inject): nobody; local (default): "
        "every peer while all endpoints are on loopback and no --zenoh-config is given, "
        "nobody otherwise; any: every peer (with the secure profile its access control "
        "decides). --fault always applies",
    )
    r.add_argument(
        "--wait-subscribers",
        type=float,
        default=10.0,
        metavar="SECONDS",
        help="wait this long for the monitor to subscribe before starting",
    )
    r.add_argument(
        "--linger",
        type=float,
        default=3.0,
        metavar="SECONDS",
        help="keep the session open this long after the last step: Zenoh has no flush, and a "
        "closing session drops what a slower subscriber has not taken yet (default 3)",
    )
    r.add_argument(
        "--descriptor-every",
        type=int,
        default=200,
        metavar="STEPS",
        help="put every filter's descriptor again every STEPS steps (default 200); a monitor "
        "that holds a changed descriptor from another peer withdraws it when this one comes",
    )
    r.add_argument(
        "--slices",
        type=_slice_count,
        default=1,
        metavar="N",
        help=f"cut each filter's batch of a step in N slices of ships, each on its own key "
        f"(.../estimates/N/s, schema version 4), so that shard K of N (fdi-service --shard "
        f"K/N) receives slice K only; N is the shards' count (default 1: whole batches; "
        f"at most {MAX_SLICES})",
    )
    r.add_argument("--log-level", default="INFO")


def _plot_parser(sub: Any) -> None:
    """The ``plot`` subcommand."""
    from .plots import SYSTEMS

    pl = sub.add_parser("plot", help="write PNG figures like Figs. 10.4-10.51 (needs matplotlib)")
    pl.add_argument("--system", choices=SYSTEMS, default="ship-ekf")
    pl.add_argument(
        "--path",
        default="circle",
        help="ship: circle|eight|complex; usv-hinf / hovercraft-flat: circle|eight|transit|"
        "lissajous|meander",
    )
    pl.add_argument("--steps", type=int, default=None, help="samples (default per system)")
    pl.add_argument("--seed", type=int, default=0)
    pl.add_argument("--out", default="plots", help="output folder")


def main(argv: Sequence[str] | None = None) -> int:
    a = parser().parse_args(argv)
    if a.command == "plot":
        from pathlib import Path

        from .plots import plot

        for f in plot(a.system, a.path, a.steps, Path(a.out), a.seed):
            print(f)
        return 0
    logging.basicConfig(level=a.log_level.upper(), format="%(asctime)s %(name)s: %(message)s")
    if a.command == "replay":
        return _replay(a)
    from .bus import SimulatorBus

    bad = []
    if not 1 <= a.ships <= MAX_SHIPS:
        bad.append(f"--ships must be in 1..{MAX_SHIPS}, got {a.ships}")
    if a.steps is not None and a.steps < 1:
        bad.append(f"--steps must be >= 1 (leave it out to run until stopped), got {a.steps}")
    bad += _shared_values(a)
    if bad:
        print(f"fleet-sim: {'; '.join(bad)}", file=sys.stderr)
        return 2
    try:
        faults = [fault_command(s, a.fleet) for s in a.fault]
    except ValueError as exc:
        print(f"fleet-sim: bad --fault: {exc}", file=sys.stderr)
        return 2
    cfg = FleetConfig.for_vessel(
        a.vessel,
        fleet=a.fleet,
        ships=a.ships,
        rows=a.grid[0],
        cols=a.grid[1],
        path=a.path,
        seed=a.seed,
        shared_sensors=a.shared_sensors,
        actuators=a.actuators,
        local_filter=a.local_filter,
    )
    fleet: Fleet | MixedFleet = Fleet(cfg)
    if a.vessels == "mixed":
        if a.hovercraft < 0 or a.usvs < 0:
            print("fleet-sim: --hovercraft and --usvs must be >= 0", file=sys.stderr)
            return 2
        fleet = MixedFleet(cfg, MixedConfig(hovercraft=a.hovercraft, usvs=a.usvs))
    stop = _stop_on_sigterm()
    with SimulatorBus(
        _zenoh_conf(a),
        fleet,
        publish_truth=not a.no_truth,
        slices=a.slices,
        descriptor_every=a.descriptor_every,
        fault_injection=fault_refusal(a),
    ) as bus:
        for cmd in faults:
            ack = bus.apply(cmd)
            if not ack.accepted:
                print(f"fleet-sim: fault rejected: {ack.message}", file=sys.stderr)
                return 2
        log.info(
            "fleet %s: %d ships%s, %dx%d grid, %s path, speed %g",
            a.fleet,
            a.ships,
            f", {a.hovercraft} hovercraft, {a.usvs} USVs" if a.vessels == "mixed" else "",
            a.grid[0],
            a.grid[1],
            a.path,
            a.speed,
        )
        steps = a.steps if a.steps is not None else 2**62
        n = _publish(bus, a, steps, stop, lambda: fleet.step_index)
        log.info("simulated %d steps", n)
    return 0


if __name__ == "__main__":
    sys.exit(main())
