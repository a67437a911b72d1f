"""``fdi-service``: the monitoring service (Zenoh in, HTTP and Zenoh alarms out)."""

from __future__ import annotations

import os

# Small stacked matrices: BLAS threads only contend on a 2-core machine (STYLE: 3-30x slower).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import contextlib
import json
import logging
import secrets
import sys
from collections.abc import AsyncIterator, Sequence

from fastapi import FastAPI

from .api import create_app
from .bus import ServiceBus
from .core.surrogate import channel_indices
from .monitor import Monitor
from .settings import Settings
from .store import ReportStore
from .zenoh_config import add_zenoh_arguments, default_endpoints, zenoh_config

#: GIL switch interval of the service process [s]
SWITCH_INTERVAL = float(os.environ.get("FDI_SWITCH_INTERVAL", "0.001"))


def split_hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"--http wants HOST:PORT, got {text!r}")
    return host, int(port)


def _channels(text: str) -> tuple[str, ...]:
    names = tuple(c.strip() for c in text.split(",") if c.strip())
    try:
        channel_indices(names)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return names


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fdi-service", description=__doc__)
    p.add_argument("--fleet", default="default", help="fleet to monitor ('*' = all)")
    add_zenoh_arguments(p, role="service")
    p.add_argument(
        "--http",
        type=split_hostport,
        default=("127.0.0.1", 8000),
        metavar="HOST:PORT",
        help="HTTP bind address (default 127.0.0.1:8000)",
    )
    p.add_argument("--db", default="data/fdi.sqlite", help="SQLite file of the reports")
    p.add_argument("--alpha", type=float, default=0.01, help="family-wise significance")
    p.add_argument("--window", type=int, default=2000, help="samples N per test window")
    p.add_argument(
        "--calibration-steps",
        type=int,
        default=1500,
        help="length of the healthy reference period [steps]",
    )
    p.add_argument(
        "--calibration-start",
        type=int,
        default=None,
        help="first step of the reference period (default: first usable)",
    )
    p.add_argument(
        "--warmup", type=int, default=300, help="track age before its samples count [steps]"
    )
    p.add_argument(
        "--target", choices=["F", "Z"], default="Z", help="residual target of the fused test"
    )
    p.add_argument(
        "--frame",
        choices=["body", "earth"],
        default="body",
        help="frame of the fused TS-ARMAX model",
    )
    p.add_argument(
        "--stride",
        type=int,
        default=None,
        help="samples between window ends (a divisor of --window; default: tumbling)",
    )
    p.add_argument(
        "--channels",
        type=_channels,
        default=("x", "y", "psi"),
        help="output channels of the fused test, e.g. x,y (default x,y,psi)",
    )
    p.add_argument(
        "--bank-channels",
        type=_channels,
        default=("x", "y", "psi"),
        help="outputs (surge, sway, yaw as x, y, psi) of the bank tests",
    )
    p.add_argument(
        "--bank-target",
        choices=["measurement", "output"],
        default="measurement",
        help="bank residual target: own next measurement or own next output",
    )
    p.add_argument(
        "--ar-basis",
        choices=["increments", "levels"],
        default="increments",
        help="AR basis of the fused model (levels only with --frame earth)",
    )
    p.add_argument(
        "--physical",
        action="store_true",
        help="run the physical-parameter test (twins of every filter; joins the alarm family)",
    )
    p.add_argument(
        "--physical-levels",
        choices=["power", "uniform"],
        default="power",
        help="split of the physical test's alpha: 'power' spends it where the window can see "
        "a change of --physical-design (weighted Bonferroni), 'uniform' equally",
    )
    p.add_argument(
        "--physical-design",
        type=float,
        default=0.005,
        help="relative parameter change the 'power' levels are tuned for (default 0.005)",
    )
    p.add_argument(
        "--no-physical-contrast",
        dest="physical_contrast",
        action="store_false",
        help="test each filter's physical score on its own, not against the same parameter's "
        "scores of the filters that share its ships (cross-filter contrasts)",
    )
    p.add_argument(
        "--fused-alarm",
        action="store_true",
        help="let the fused global test raise alarms (off: it is reported only)",
    )
    p.add_argument(
        "--fused-validation-steps",
        type=int,
        default=2000,
        help="steps after the reference whose fault-free windows measure the fused test's "
        "out-of-sample variance factor (0: none; the fused test raises no alarm until then)",
    )
    p.add_argument(
        "--fused-learning-steps",
        type=int,
        default=8000,
        help="steps after the reference whose alarm-free windows keep refining the fused "
        "test's variance factor after the validation (then it stays fixed)",
    )
    p.add_argument(
        "--fused-min-rule-share",
        type=float,
        default=0.1,
        help="the fused tests of a window cover the rules (cells) whose consequents it "
        "informs at least this share of the reference's rate (0: every rule)",
    )
    p.add_argument(
        "--fused-null",
        choices=["chi2", "empirical"],
        default="empirical",
        help="null of the fused global test once validated: 'chi2' (t / variance factor as "
        "chi2(dof)) or 'empirical' (default: the p-value of t / dof under the validation and "
        "learning windows' learned null)",
    )
    p.add_argument(
        "--fused-null-dof",
        type=float,
        default=6.0,
        help="cap on the dof of the empirical null's Student t (heavier tails than the "
        "learned windows show; default 6)",
    )
    p.add_argument(
        "--no-fused-test",
        dest="fused_test",
        action="store_false",
        help="skip the fused TS-ARMAX model and its tests: for large grids, where its "
        "L (C q + 2) parameters cost O(L^2) per sample (the bank and physical tests remain)",
    )
    p.add_argument(
        "--reference-samples",
        type=int,
        default=40_000,
        help="most fused samples the reference keeps (a larger fleet keeps a fixed subset "
        "of its ships' tracks)",
    )
    p.add_argument("--lag-depth", type=int, default=None, help="fixed I (default: from data)")
    p.add_argument("--queue-size", type=int, default=10_000, help="ingest queue bound [messages]")
    p.add_argument(
        "--queue-mb",
        type=float,
        default=64.0,
        help="ingest queue bound [MiB of payload]; beyond either bound the publisher is held "
        "back, then messages are dropped (counted as overload)",
    )
    p.add_argument(
        "--queue-wait",
        type=float,
        default=5.0,
        help="seconds a message may wait for room in a full queue before it is dropped",
    )
    p.add_argument("--log-level", default="INFO")
    p.add_argument(
        "--log-format",
        choices=["text", "json"],
        default="text",
        help="json: one JSON object per log record (structured logs)",
    )
    p.add_argument(
        "--protect-reads",
        action="store_true",
        help="require the bearer token for reads too (mutations always need it)",
    )
    p.add_argument(
        "--token-file",
        default=None,
        help="file of the API token (default: api-token beside --db; generated if missing; "
        "FDI_API_TOKEN overrides)",
    )
    p.add_argument(
        "--durable",
        action="store_true",
        help="SQLite synchronous=FULL: reports survive power loss, not only kill -9",
    )
    return p


def settings_from_args(argv: Sequence[str] | None = None) -> Settings:
    a = vars(parser().parse_args(argv))
    host, port = a.pop("http")
    ns = argparse.Namespace(**a)
    a["zenoh_listen"], a["zenoh_connect"], _ = default_endpoints(ns, role="service")
    if a["ar_basis"] == "levels" and a["frame"] != "earth":
        parser().error("--ar-basis levels needs --frame earth")
    if a["stride"] is not None and a["window"] % a["stride"]:
        parser().error(f"--stride {a['stride']} must divide --window {a['window']}")
    return Settings(http_host=host, http_port=port, **a)


def api_token(settings: Settings) -> str:
    """The bearer token: FDI_API_TOKEN, else the token file, else a new one saved there.

    A generated token is printed once (to stderr) and kept in the file (mode 600), so that
    a restart and the ``fdi`` CLI on this machine use the same one.
    """
    if settings.api_token is not None:
        return settings.api_token.get_secret_value()
    path = settings.token_file or settings.db.parent / "api-token"
    if path.exists():
        token = path.read_text().strip()
        if token:
            return token
    token = secrets.token_urlsafe(32)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    print(f"fdi-service: generated API token (kept in {path}): {token}", file=sys.stderr)
    return token


class JsonFormatter(logging.Formatter):
    """One JSON object per record: time, level, logger, message (and the exception)."""

    def format(self, record: logging.LogRecord) -> str:
        out = {
            "time": self.formatTime(record, "%Y-%m-%dT%H:%M:%S"),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
        }
        if record.exc_info:
            out["exception"] = self.formatException(record.exc_info)
        return json.dumps(out)


def build(settings: Settings) -> FastAPI:
    """Wire monitor, store, Zenoh bus and HTTP app; the bus runs in the app's lifespan."""
    token = api_token(settings)
    store = ReportStore(settings.db, durable=settings.durable)
    monitor = Monitor(settings.monitor_config())
    conf = zenoh_config(
        listen=settings.zenoh_listen,
        connect=settings.zenoh_connect,
        file=settings.zenoh_config,
        mode=None if settings.zenoh_config is not None else "peer",
    )
    bus = ServiceBus(
        conf,
        settings.fleet,
        monitor,
        store,
        queue_size=settings.queue_size,
        queue_bytes=int(settings.queue_mb * (1 << 20)),
        put_timeout=settings.queue_wait,
    )

    @contextlib.asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        bus.start()
        try:
            yield
        finally:
            bus.stop()
            store.close()

    return create_app(
        bus, store, token=token, protect_reads=settings.protect_reads, lifespan=lifespan
    )


def main(argv: Sequence[str] | None = None) -> None:
    import uvicorn

    settings = settings_from_args(argv)
    # the ingest worker and the HTTP server share the GIL: hand it over every 1 ms instead
    # of 5 ms. Measured with benchmarks/api_load.py (100 ships, wrk -c32): the same request
    # latency, but with 5 ms the worker fell behind (queue 208 deep, 2,680 samples/s against
    # 3,610 with 1 ms)
    sys.setswitchinterval(SWITCH_INTERVAL)
    handler = logging.StreamHandler()
    handler.setFormatter(
        JsonFormatter()
        if settings.log_format == "json"
        else logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
    )
    logging.basicConfig(level=settings.log_level.upper(), handlers=[handler])
    app = build(settings)
    logging.getLogger(__name__).info(
        "fdi-service: fleet %s, zenoh listen %s connect %s, http %s:%d, db %s",
        settings.fleet,
        settings.zenoh_listen,
        settings.zenoh_connect,
        settings.http_host,
        settings.http_port,
        settings.db,
    )
    uvicorn.run(
        app,
        host=settings.http_host,
        port=settings.http_port,
        log_level="warning",
        timeout_graceful_shutdown=3,  # open event streams never end by themselves
    )


if __name__ == "__main__":
    main()
