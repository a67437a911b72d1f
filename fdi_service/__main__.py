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
import sqlite3
import sys
from collections.abc import AsyncIterator, Sequence
from pathlib import Path
from typing import NoReturn

from fastapi import FastAPI
from pydantic import ValidationError

from .api import create_app
from .bus import ZenohBus
from .cluster.election import rank_name
from .cluster.shards import ShardSpec
from .cluster.signed import read_key
from .deployment import Deployment, Role
from .httpserver import HttpLimits, serve
from .ingest import tune_malloc
from .monitor import Monitor, MonitorConfig
from .options import ServiceOptions, add_arguments
from .runtime import ServiceRuntime
from .schema import check_fleet_name
from .settings import Settings, SettingsBase
from .store import ReportStore, StoreError
from .zenoh_config import add_zenoh_arguments, default_endpoints, zenoh_config

#: GIL switch interval of the service process [s]
SWITCH_INTERVAL = float(os.environ.get("FDI_SWITCH_INTERVAL", "0.001"))


#: the shortest API token accepted from FDI_API_TOKEN or a token file [characters]
MIN_TOKEN = 16


def split_hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise argparse.ArgumentTypeError(
            f"--http wants HOST:PORT with a port in 0-65535, got {text!r}"
        )
    return host, int(port)


class OneLineParser(argparse.ArgumentParser):
    """argparse that says a bad value in one line (and exit 2), not the whole usage."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (--help lists the options)\n")


def _validation_line(exc: ValidationError) -> str:
    """A pydantic error of the settings as one line per field: its flag (or FDI_ variable),
    the value and what is allowed."""
    parts = []
    for e in exc.errors():
        name = str(e["loc"][0]) if e["loc"] else ""
        flag = f"--{name.replace('_', '-')} (FDI_{name.upper()})" if name else "settings"
        value = f" {e['input']}" if name and not isinstance(e["input"], dict) else ""
        parts.append(f"{flag}{value}: {e['msg'][0].lower()}{e['msg'][1:]}")
    return "; ".join(parts)


def check_fleet(fleet: str) -> None:
    """ValueError unless ``fleet`` is '*' or a fleet name (one chunk of the key space)."""
    if fleet != "*":
        try:
            check_fleet_name(fleet)
        except ValueError as exc:
            raise ValueError(f"--fleet: {exc}, or '*' for every fleet") from None


def check_db(db: Path) -> None:
    """ValueError unless ``db`` names a file that is, or can become, an SQLite database."""
    if str(db) in ("", ".") or db.is_dir():
        raise ValueError(f"--db {str(db)!r}: a database file is needed, not a folder")
    folder = db.parent if str(db.parent) else Path(".")
    for path, what in ((db, "the file"), (folder, "its folder")):
        # a read-only file system refuses even root (os.access answers EROFS)
        if path.exists() and not os.access(path, os.W_OK):
            raise ValueError(
                f"--db {str(db)!r}: {what} is read-only; the service writes the database, "
                "its write-ahead log and its lock file beside it"
            )
    if db.exists():
        try:
            con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
            try:
                con.execute("PRAGMA schema_version").fetchone()
            finally:
                con.close()
        except sqlite3.Error as exc:
            raise ValueError(f"--db {str(db)!r}: not an SQLite database ({exc})") from None


def role(svc: ServiceOptions) -> tuple[Role, bytes]:
    """This process's part in a deployment and the deployment's key (ValueError naming the
    flag that is wrong)."""
    if svc.shard is not None and svc.aggregate:
        raise ValueError("--shard and --aggregate: a process is one or the other")
    if svc.shard is None and not svc.aggregate:
        return Role("single"), b""
    spec = None if svc.shard is None else ShardSpec.parse(svc.shard)
    if svc.cluster_key_file is None:
        raise ValueError(
            "--cluster-key-file is needed with --shard and --aggregate: the calibration the "
            "aggregator hands its shards is signed with the key every process shares"
        )
    key = read_key(svc.cluster_key_file)
    if spec is not None:
        return Role("shard", spec, spec.count), key
    return Role("aggregator", None, svc.shards), key


def parser() -> argparse.ArgumentParser:
    """The flags: Zenoh endpoints, ``--http``, and one per option of ServiceOptions and
    MonitorConfig (:func:`fdi_service.options.add_arguments`, grouped by family)."""
    p = OneLineParser(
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
        svc = settings.service_options()
        check_fleet(svc.fleet)
        check_db(svc.db)
        role(svc)
    except ValidationError as exc:
        p.error(_validation_line(exc))
    except ValueError as exc:
        p.error(" ".join(str(exc).split()))
    return settings


def api_token(settings: SettingsBase) -> str:
    """The bearer token: FDI_API_TOKEN, else the token file, else a new one saved there.

    A generated token is printed once (to stderr) and kept in the file (mode 600), so that
    a restart and the ``fdi`` CLI on this machine use the same one.
    """
    if settings.api_token is not None:
        return _long_enough(settings.api_token.get_secret_value(), "FDI_API_TOKEN")
    svc = settings.service_options()
    path = svc.token_file or svc.db.parent / "api-token"
    if path.exists():
        token = path.read_text().strip()
        if token:
            return _long_enough(token, f"the token file {path}")
    token = secrets.token_urlsafe(32)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    print(f"fdi-service: generated API token (kept in {path}): {token}", file=sys.stderr)
    return token


def _long_enough(token: str, where: str, instead: str = "unset it to have one generated") -> str:
    """``token``, or ValueError if it is shorter than MIN_TOKEN (an empty FDI_API_TOKEN
    would let every request through)."""
    if len(token) < MIN_TOKEN:
        raise ValueError(
            f"{where} holds a token of {len(token)} characters: at least {MIN_TOKEN} are "
            f"needed ({instead})"
        )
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
    read_token = None
    if settings.api_read_token is not None:
        secret = settings.api_read_token.get_secret_value()
        read_token = _long_enough(secret, "FDI_API_READ_TOKEN", "or unset it")
    token = api_token(settings)
    store = ReportStore(
        svc.db,
        durable=svc.durable,
        max_mb=svc.db_max_mb,
        queue_writes=svc.store_queue,
        queue_mb=svc.store_queue_mb,
    )
    kind, key = role(svc)
    monitor = Monitor(
        settings.monitor_config(),
        shard=kind.shard,
        aggregate=kind.n_shards if kind.kind == "aggregator" else None,
        block_steps=svc.partial_steps,
    )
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
        max_fleets=svc.max_fleets,
    )
    if kind.kind != "single":
        monitor.source = runtime.instance
        runtime.deployment = Deployment(
            runtime, kind, key, svc.partial_steps, rank_name(runtime.instance)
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

    if read_token == token:
        raise ValueError("FDI_API_READ_TOKEN is the write token: give reads a token of their own")
    if read_token is not None and not svc.protect_reads:
        logging.getLogger(__name__).warning(
            "FDI_API_READ_TOKEN is set but reads are open (--protect-reads is off)"
        )
    return create_app(
        runtime,
        store,
        token=token,
        protect_reads=svc.protect_reads,
        read_token=read_token,
        lifespan=lifespan,
    )


def main(argv: Sequence[str] | None = None) -> None:
    settings = settings_from_args(argv)
    svc = settings.service_options()
    # the ingest worker and the HTTP server share the GIL: hand it over every 1 ms instead
    # of 5 ms: the same request latency under load, but with 5 ms the worker fell behind
    # (benchmarks/api_load.py, docs/benchmarks.md "Load")
    sys.setswitchinterval(SWITCH_INTERVAL)
    tune_malloc()
    handler = logging.StreamHandler()
    handler.setFormatter(
        JsonFormatter()
        if svc.log_format == "json"
        else logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
    )
    logging.basicConfig(level=svc.log_level.upper(), handlers=[handler])
    try:
        app = build(settings)
    except (ValueError, StoreError) as exc:
        print(f"fdi-service: error: {exc}", file=sys.stderr)
        sys.exit(2)
    logging.getLogger(__name__).info(
        "fdi-service: fleet %s, zenoh listen %s connect %s, http %s:%d, db %s",
        svc.fleet,
        settings.zenoh_listen,
        settings.zenoh_connect,
        settings.http_host,
        settings.http_port,
        svc.db,
    )
    limits = HttpLimits(svc.http_max_connections, svc.http_header_timeout, svc.http_keep_alive)
    serve(app, settings.http_host, settings.http_port, limits)


if __name__ == "__main__":
    main()
