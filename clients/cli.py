"""``fdi``: command-line client of fleet-fdi, and ``fdi demo``, the main job in one command.

Commands (docs/clients.md): ``health``, ``filters``, ``history``, ``diagnosis``, ``reports``,
``alarms``, ``calibrate``, ``config``, ``inject``, ``watch`` (live table from the event
stream), ``listen`` (Zenoh only), ``scenario run``, ``demo``.
Common flags: ``--fleet``, ``--api``, ``--token``, ``--token-file``, ``--zenoh-connect``,
``--zenoh-listen``, ``--zenoh-config``, ``--json``.
Exit codes: 0 success; 1 an error, a rejected request, a failed scenario or (``filters
--check``) a faulty or unmonitored filter; 2 bad usage; 130 interrupted.
"""

from __future__ import annotations

import argparse
import faulthandler
import json
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from fdi_service.schema import (
    FAULT_KINDS,
    PHYSICAL_PARAMETERS,
    FilterHealth,
)
from fdi_service.zenoh_config import (
    DEFAULT_ENDPOINT,
    add_zenoh_arguments,
    default_endpoints,
    zenoh_config,
)

from . import demo, security
from .api_client import (
    DEFAULT_API,
    FdiClient,
    FdiError,
    Invalid,
    ServiceEvent,
    read_token,
)
from .display import fmt_test, print_diagnosis, print_json
from .faults import NoSimulator, fault_command, inject


def _common() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(add_help=False)
    p.add_argument("--fleet", default="default", help="fleet id (default: default)")
    p.add_argument("--api", default=DEFAULT_API, help=f"service URL (default {DEFAULT_API})")
    p.add_argument(
        "--token", default=None, help="API token (default: FDI_API_TOKEN, then the file)"
    )
    p.add_argument(
        "--token-file", default=None, help="file of the API token (default data/api-token)"
    )
    add_zenoh_arguments(p, role="client")
    p.add_argument("--json", action="store_true", help="print JSON")
    return p


def parser() -> argparse.ArgumentParser:
    common = _common()
    p = argparse.ArgumentParser(prog="fdi", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("health", parents=[common], help="service status and ingest counters")
    f = sub.add_parser("filters", parents=[common], help="filter health")
    f.add_argument(
        "--check",
        action="store_true",
        help="exit 1 if any filter is faulty or unmonitored (no test covers it)",
    )
    f.add_argument(
        "--status", choices=["calibrating", "healthy", "faulty", "unmonitored"], default=None
    )
    h = sub.add_parser("history", parents=[common], help="one filter's statistics per window")
    h.add_argument("filter_id", type=int)
    h.add_argument("--limit", type=int, default=20)
    h.add_argument("--since", type=float, default=None, help="windows ending after [s]")
    h.add_argument("--until", type=float, default=None, help="windows ending at or before [s]")
    sub.add_parser("diagnosis", parents=[common], help="the latest window's diagnosis")
    r = sub.add_parser("reports", parents=[common], help="window history")
    r.add_argument("--limit", type=int, default=20)
    r.add_argument("--since", type=float, default=None, help="windows ending after [s]")
    r.add_argument("--alarm", action="store_true", help="only windows with an alarm")
    al = sub.add_parser("alarms", parents=[common], help="status transitions")
    al.add_argument("--filter-id", type=int, default=None)
    al.add_argument("--limit", type=int, default=20)
    ca = sub.add_parser("calibrate", parents=[common], help="recalibrate on a coming period")
    ca.add_argument("--start-step", type=int, default=None, help="first step (default: next)")
    ca.add_argument("--steps", type=int, default=None, help="length (default: as configured)")
    co = sub.add_parser("config", parents=[common], help="show or change the method options")
    co.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="e.g. alpha=0.005, window=1000, lag_policy=fixed, lag_depth=30, "
        "channels=x,y (repeatable)",
    )
    w = sub.add_parser("watch", parents=[common], help="live filter table from the events")
    w.add_argument("--count", type=int, default=None, help="stop after N windows")
    w.add_argument("--duration", type=float, default=None, help="stop after [s] wall time")
    li = sub.add_parser("listen", parents=[common], help="alarms and health over Zenoh only")
    li.add_argument("--count", type=int, default=None, help="stop after N messages")
    li.add_argument("--duration", type=float, default=None, help="stop after [s] wall time")
    sc = sub.add_parser("scenario", help="scripted fault-injection scenarios")
    sc_sub = sc.add_subparsers(dest="scenario_command", required=True)
    scr = sc_sub.add_parser("run", parents=[common], help="run scenario files and check them")
    scr.add_argument("files", nargs="+", metavar="FILE")
    scr.add_argument(
        "--attach",
        action="store_true",
        help="use the running service (--api) and simulator (--zenoh-connect)",
    )
    scr.add_argument(
        "--report", default="scenario-report.json", help="JSON report (default %(default)s)"
    )
    i = sub.add_parser(
        "inject", parents=[common], help="inject a fault into a local filter or a sensor"
    )
    target = i.add_mutually_exclusive_group(required=True)
    target.add_argument("--filter", type=int, help="filter id (model and tuning faults)")
    target.add_argument(
        "--sensor", type=int, help="sensor id (sensor faults; 0 = a replay's shared feed)"
    )
    i.add_argument(
        "--kind",
        choices=tuple(FAULT_KINDS),
        default="param",
        help="what changes: a model parameter (param, the default, with --param), Q or R by a "
        "factor (q_scale, r_scale), a sensor's bias_x, bias_y [m], bias_psi [rad], "
        "latency [s] or dropout [share]",
    )
    i.add_argument("--param", choices=PHYSICAL_PARAMETERS, help="the parameter (kind param)")
    i.add_argument(
        "--change",
        required=True,
        help="param: relative change, e.g. 0.5%% or 0.005; q_scale, r_scale: factor, e.g. 10; "
        "sensor kinds: the size in the kind's unit",
    )
    i.add_argument("--at", type=float, default=None, help="start [simulated s] (default now)")
    i.add_argument("--end", type=float, default=None, help="repair time [simulated s]")
    i.add_argument("--timeout", type=float, default=5.0)
    security.add_parser(sub)
    demo.add_parser(sub, common)
    return p


# ------------------------------------------------------------------ commands
def cmd_health(a: argparse.Namespace, c: FdiClient) -> int:
    h = c.health()
    if a.json:
        print_json(h.model_dump())
    else:
        ing = h.ingest
        print(f"status {h.status}  uptime {h.uptime_s:.0f} s  fleets {h.fleets}")
        print(
            f"received {ing.received}  processed {ing.processed}  "
            f"dropped {ing.dropped_total} {ing.dropped}  queue {ing.queue_depth}"
        )
    return 0


def _filter_table(rows: list[FilterHealth]) -> list[str]:
    out = [f"{'filter':>6} {'status':>11} {'centre [m]':>20} {'bank':>16} {'window':>7}"]
    for r in rows:
        centre = f"({r.cell_centre[0]:.0f}, {r.cell_centre[1]:.0f})"
        bank = fmt_test(None if r.bank is None else r.bank.model_dump())
        win = "-" if r.window_index is None else str(r.window_index)
        note = "" if r.note is None else f"  {r.note}"
        out.append(f"{r.filter_id:>6} {r.status:>11} {centre:>20} {bank:>16} {win:>7}{note}")
    return out


def cmd_filters(a: argparse.Namespace, c: FdiClient) -> int:
    rows = c.filters(a.fleet, status=a.status)
    if a.json:
        print_json([r.model_dump() for r in rows])
    else:
        print("\n".join(_filter_table(rows)))
    return 1 if a.check and any(r.status in ("faulty", "unmonitored") for r in rows) else 0


def cmd_history(a: argparse.Namespace, c: FdiClient) -> int:
    h = c.history(a.fleet, a.filter_id, since=a.since, until=a.until, limit=a.limit)
    if a.json:
        print_json(h.model_dump())
        return 0
    for w in reversed(h.items):
        print(
            f"window {w.window_index:>4} [{w.window_start:>7.0f}, {w.window_end:>7.0f}] s  "
            f"{w.status:>11}  bank {fmt_test(w.bank)}  min-max {fmt_test(w.minmax)}"
        )
    return 0


def cmd_alarms(a: argparse.Namespace, c: FdiClient) -> int:
    rows = c.alarms(a.fleet, filter_id=a.filter_id, limit=a.limit)
    if a.json:
        print_json([r.model_dump() for r in rows])
        return 0
    for t in reversed(rows):
        w = "" if t.window_index is None else f" window {t.window_index}"
        by = f" by {', '.join(t.raised_by)}" if t.raised_by else ""
        print(f"{t.created_at}  filter {t.filter_id}: {t.previous} -> {t.status}{w}{by}")
    return 0


def cmd_calibrate(a: argparse.Namespace, c: FdiClient) -> int:
    r = c.calibrate(a.fleet, start_step=a.start_step, steps=a.steps)
    if a.json:
        print_json(r.model_dump())
    else:
        print(
            f"fleet {r.fleet} {r.state}: reference steps "
            f"{r.start_step}-{r.start_step + r.steps - 1}"
        )
    return 0


def _config_value(key: str, text: str) -> Any:
    if key in ("channels", "bank_channels"):
        return [t.strip() for t in text.split(",") if t.strip()]
    if text.lower() in ("true", "false"):
        return text.lower() == "true"
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def cmd_config(a: argparse.Namespace, c: FdiClient) -> int:
    changes: dict[str, Any] = {}
    for item in a.set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            print(f"fdi config: --set wants KEY=VALUE, got {item!r}", file=sys.stderr)
            return 2
        changes[key.strip()] = _config_value(key.strip(), value.strip())
    view = c.set_config(a.fleet, **changes) if changes else c.config(a.fleet)
    if a.json:
        print_json(view.model_dump())
    else:
        for k, v in view.config.items():
            print(f"{k:>18} = {v}")
        print(f"{'lag_policy':>18} = {view.lag_policy}")
        if view.recalibrating:
            print("(this change started a recalibration)")
    return 0


def cmd_watch(a: argparse.Namespace, c: FdiClient) -> int:
    """A live table: redrawn on every window (plain lines when not on a terminal)."""
    tty = sys.stdout.isatty() and not a.json
    t_end = None if a.duration is None else time.monotonic() + a.duration
    windows = 0
    stream = c.events(a.fleet)
    rows = c.filters(a.fleet)
    if tty:
        _redraw(a.fleet, rows, "waiting for the next window ...")
    for ev in stream:
        if a.json:
            print(json.dumps({"id": ev.id, "event": ev.kind, "data": ev.data}), flush=True)
        elif ev.kind == "window":
            rows = c.filters(a.fleet)
            line = f"window {ev.data['window_index']}: {ev.data['summary']}"
            if tty:
                _redraw(a.fleet, rows, line)
            else:
                print(line, flush=True)
        elif not tty:
            print(_event_line(ev), flush=True)
        if ev.kind == "window":
            windows += 1
        if (a.count is not None and windows >= a.count) or (
            t_end is not None and time.monotonic() > t_end
        ):
            break
    return 0


def _event_line(ev: ServiceEvent) -> str:
    d = ev.data
    if ev.kind == "status":
        return f"filter {d['filter_id']}: {d['previous']} -> {d['status']} ({d['summary']})"
    who = "no filter isolated" if d["filter_id"] < 0 else f"filter {d['filter_id']} faulty"
    return f"ALARM window {d['window_index']}: {who} ({', '.join(d['raised_by'])})"


def _redraw(fleet: str, rows: list[FilterHealth], line: str) -> None:
    print("\x1b[H\x1b[2J", end="")
    print(f"fleet {fleet}  {time.strftime('%H:%M:%S')}  (Ctrl-C stops)")
    print("\n".join(_filter_table(rows)))
    print(line, flush=True)


#: after Ctrl-C or SIGTERM, the seconds that ``listen``'s teardown (the Listener's
#: subscribers, the Zenoh session, the interpreter's exit) may take before every thread's
#: traceback goes to stderr and the process exits with 1
TEARDOWN_S = 20.0


class _Stop:
    """SIGINT and SIGTERM as a flag the main loop polls, not as an exception.

    A ``KeyboardInterrupt`` is raised wherever the main thread happens to be: between a
    lock's acquire and its release (a ``queue.Queue``'s, which a Zenoh callback thread then
    waits on for ever), or inside a Zenoh call. Here the handler only sets an event; the
    loop ends at its next poll (0.5 s at most) and the session closes on the normal path.
    Once a signal came, ``faulthandler`` bounds the rest: if the process has not exited
    ``TEARDOWN_S`` later, it prints every thread's traceback and exits (status 1), so a
    teardown that hangs is seen and never leaves an operator's terminal or a script stuck.
    Outside the main thread (``signal`` refuses it there) nothing is installed.
    """

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signum = 0
        self._old: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._on_signal)

    def _on_signal(self, signum: int, _frame: object) -> None:
        self.signum = signum
        self.event.set()
        faulthandler.dump_traceback_later(TEARDOWN_S, exit=True)
        self.restore()  # a second Ctrl-C interrupts at once, as it did before

    def restore(self) -> None:
        """Give the signals back their earlier handlers."""
        for sig, handler in self._old.items():
            signal.signal(sig, handler)
        self._old = {}

    def status(self, code: int) -> int:
        """``code``, or 128 + the signal's number if one stopped the run (130 for Ctrl-C)."""
        return 128 + self.signum if self.signum else code


def cmd_listen(a: argparse.Namespace) -> int:
    """Alarms and health over Zenoh only: the current health first, then what comes, until
    ``--count`` messages, ``--duration`` or Ctrl-C / SIGTERM (exit status 130 / 143)."""
    stop = _Stop()
    try:
        return stop.status(_listen(a, stop.event))
    finally:
        stop.restore()


def _listen(a: argparse.Namespace, stop: threading.Event) -> int:
    import queue

    from .listener import Listener

    q: queue.Queue[tuple[str, Any]] = queue.Queue()
    t_end = None if a.duration is None else time.monotonic() + a.duration
    n = 0
    with (
        _session(a) as s,
        Listener(
            s,
            a.fleet,
            on_alarm=lambda e: q.put(("alarm", e)),
            on_health=lambda h: q.put(("health", h)),
            on_notice=lambda m: q.put(("notice", m)),
        ) as lis,
    ):
        for h in lis.current():
            q.put(("health", h))
        while (a.count is None or n < a.count) and not stop.is_set():
            left = None if t_end is None else t_end - time.monotonic()
            if left is not None and left <= 0:
                break
            try:
                kind, msg = q.get(timeout=0.5 if left is None else min(0.5, left))
            except queue.Empty:
                continue
            n += 1
            if a.json:
                print(json.dumps({"kind": kind, **msg.model_dump()}), flush=True)
            elif kind == "alarm":
                who = "unisolated" if msg.filter_id < 0 else f"filter {msg.filter_id}"
                print(
                    f"alarm  {msg.fleet} window {msg.window_index}: {who}: {msg.summary}",
                    flush=True,
                )
            elif kind == "notice":
                print(f"notice {msg.fleet} {msg.kind}: {msg.summary}", flush=True)
            else:
                bank = (
                    ""
                    if msg.bank is None
                    else f" bank {msg.bank.statistic:.1f}/{msg.bank.threshold:.1f}"
                )
                print(f"health {msg.fleet} filter {msg.filter_id}: {msg.status}{bank}", flush=True)
    return 0


def cmd_scenario(a: argparse.Namespace) -> int:
    from .scenario import run

    connect = list(a.zenoh_connect or []) or [DEFAULT_ENDPOINT]
    return run(
        a.files,
        api=a.api if a.attach else None,
        connect=connect,
        report=Path(a.report),
    )


def cmd_diagnosis(a: argparse.Namespace, c: FdiClient) -> int:
    d = c.diagnosis(a.fleet)
    if a.json:
        print_json(d.model_dump(by_alias=True))
    else:
        print_diagnosis(d)
    return 0


def cmd_reports(a: argparse.Namespace, c: FdiClient) -> int:
    rows = c.reports(a.fleet, limit=a.limit, since=a.since, alarm=a.alarm)
    if a.json:
        print_json([r.model_dump(by_alias=True) for r in rows])
    else:
        for d in reversed(rows):
            print(
                f"window {d.window_index:>4} [{d.window_start:>7.0f}, {d.window_end:>7.0f}] s  "
                f"alarm={'YES' if d.alarm else 'no ':3}  isolated={d.isolated}  "
                f"raised_by={d.raised_by}"
            )
    return 0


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
        cmd = fault_command(
            a.fleet, a.filter, a.param, a.change, a.at, a.end, kind=a.kind, sensor_id=a.sensor
        )
    except ValidationError as exc:
        why = "; ".join(str(e["msg"]).removeprefix("Value error, ") for e in exc.errors())
        print(f"fdi inject: {why}", file=sys.stderr)
        return 2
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
        print_json(ack.model_dump())
    else:
        print(("accepted: " if ack.accepted else "rejected: ") + ack.message)
    return 0 if ack.accepted else 1


def main(argv: Sequence[str] | None = None) -> int:
    a = parser().parse_args(argv)
    try:
        if a.command == "inject":
            return cmd_inject(a)
        if a.command == "demo":
            return demo.cmd_demo(a)
        if a.command == "listen":
            return cmd_listen(a)
        if a.command == "scenario":
            return cmd_scenario(a)
        if a.command == "security":
            return security.cmd_security(a)
        token = a.token or read_token(a.token_file)
        with FdiClient(a.api, token=token) as c:
            return {
                "health": cmd_health,
                "filters": cmd_filters,
                "history": cmd_history,
                "diagnosis": cmd_diagnosis,
                "reports": cmd_reports,
                "alarms": cmd_alarms,
                "calibrate": cmd_calibrate,
                "config": cmd_config,
                "watch": cmd_watch,
            }[a.command](a, c)
    except Invalid as exc:
        print(f"fdi {a.command}: invalid {', '.join(exc.fields)}: {exc.detail}", file=sys.stderr)
        return 1
    except FdiError as exc:
        print(f"fdi {a.command}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
