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
from pydantic import ValidationError

from .api import create_app
from .bus import ZenohBus
from .monitor import Monitor, MonitorConfig
from .options import ServiceOptions, add_arguments
from .runtime import ServiceRuntime
from .settings import Settings, SettingsBase
from .store import ReportStore
from .zenoh_config import add_zenoh_arguments, default_endpoints, zenoh_config

#: GIL switch interval of the service process [s]
SWITCH_INTERVAL = float(os.environ.get("FDI_SWITCH_INTERVAL", "0.001"))


def split_hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise argparse.ArgumentTypeError(f"--http wants HOST:PORT, got {text!r}")
    return host, int(port)


def parser() -> argparse.ArgumentParser:
    """The flags: Zenoh endpoints, ``--http``, and one per option of ServiceOptions and
    MonitorConfig (:func:`fdi_service.options.add_arguments`, grouped by family)."""
    p = argparse.ArgumentParser(
        prog="fdi-service",
        description=__doc__,
        epilog="Every option also reads an FDI_<NAME> environment variable (e.g. FDI_ALPHA, "
        "FDI_HTTP_PORT, FDI_API_TOKEN); a flag given here wins over it.",
    )
    add_zenoh_arguments(p, role="service")
    p.add_argument(
        "--http",
        type=split_hostport,
        default=argparse.SUPPRESS,
        metavar="HOST:PORT",
        help="HTTP bind address (default 127.0.0.1:8000)",
    )
    add_arguments(p, ServiceOptions)
    add_arguments(p, MonitorConfig)
    return p


def settings_from_args(argv: Sequence[str] | None = None) -> SettingsBase:
    """Settings from the flags given, else the ``FDI_*`` environment, else the defaults."""
    p = parser()
    a = vars(p.parse_args(argv))
    if "http" in a:
        a["http_host"], a["http_port"] = a.pop("http")
    names = ("zenoh_listen", "zenoh_connect", "zenoh_config")
    zenoh = argparse.Namespace(**{k: a.pop(k) for k in names})
    if zenoh.zenoh_listen or zenoh.zenoh_connect or zenoh.zenoh_config:
        listen, connect, conf = default_endpoints(zenoh, role="service")
        a.update(zenoh_listen=listen, zenoh_connect=connect, zenoh_config=conf)
    try:
        settings = Settings(**a)
        settings.monitor_config()
    except (ValidationError, ValueError) as exc:
        p.error(str(exc))
    return settings


def api_token(settings: SettingsBase) -> str:
    """The bearer token: FDI_API_TOKEN, else the token file, else a new one saved there.

    A generated token is printed once (to stderr) and kept in the file (mode 600), so that
    a restart and the ``fdi`` CLI on this machine use the same one.
    """
    if settings.api_token is not None:
        return settings.api_token.get_secret_value()
    svc = settings.service_options()
    path = svc.token_file or svc.db.parent / "api-token"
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


def build(settings: SettingsBase) -> FastAPI:
    """Wire monitor, store, runtime, Zenoh bus and HTTP app; the bus (and with it the
    runtime's worker) runs in the app's lifespan."""
    svc = settings.service_options()
    token = api_token(settings)
    store = ReportStore(svc.db, durable=svc.durable)
    monitor = Monitor(settings.monitor_config())
    conf = zenoh_config(
        listen=settings.zenoh_listen,
        connect=settings.zenoh_connect,
        file=settings.zenoh_config,
        mode=None if settings.zenoh_config is not None else "peer",
    )
    runtime = ServiceRuntime(
        monitor,
        store,
        queue_size=svc.queue_size,
        queue_bytes=int(svc.queue_mb * (1 << 20)),
        put_timeout=svc.queue_wait,
    )
    bus = ZenohBus(conf, svc.fleet, runtime)

    @contextlib.asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        bus.start()
        try:
            yield
        finally:
            bus.stop()
            store.close()

    return create_app(
        runtime, store, token=token, protect_reads=svc.protect_reads, lifespan=lifespan
    )


def main(argv: Sequence[str] | None = None) -> None:
    import uvicorn

    settings = settings_from_args(argv)
    svc = settings.service_options()
    # the ingest worker and the HTTP server share the GIL: hand it over every 1 ms instead
    # of 5 ms: the same request latency under load, but with 5 ms the worker fell behind
    # (benchmarks/api_load.py, docs/benchmarks.md "Load")
    sys.setswitchinterval(SWITCH_INTERVAL)
    handler = logging.StreamHandler()
    handler.setFormatter(
        JsonFormatter()
        if svc.log_format == "json"
        else logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
    )
    logging.basicConfig(level=svc.log_level.upper(), handlers=[handler])
    app = build(settings)
    logging.getLogger(__name__).info(
        "fdi-service: fleet %s, zenoh listen %s connect %s, http %s:%d, db %s",
        svc.fleet,
        settings.zenoh_listen,
        settings.zenoh_connect,
        settings.http_host,
        settings.http_port,
        svc.db,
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
