"""Building Zenoh configurations at the command-line edge (peer on loopback by default)."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def zenoh_config(
    *,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    mode: str | None = "peer",
    file: str | Path | None = None,
) -> Any:
    """A ``zenoh.Config`` with multicast scouting off and the given endpoints.

    Parameters
    ----------
    listen, connect : sequences of str
        Zenoh endpoints such as ``tcp/127.0.0.1:7447`` or ``tls/localhost:7448``; empty
        keeps the file's (or Zenoh's default).
    mode : {"peer", "client", "router"} or None
        None keeps the file's mode.
    file : path, optional
        A Zenoh JSON5 configuration (TLS, access control, ...: docs/operations.md "Zenoh over TLS");
        ``listen``, ``connect`` and ``mode`` override its values.
    """
    import zenoh

    conf = zenoh.Config.from_file(str(file)) if file is not None else zenoh.Config()
    if mode is not None:
        conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    return conf


def add_zenoh_arguments(p: argparse.ArgumentParser, *, role: str) -> None:
    """The common ``--zenoh-listen`` / ``--zenoh-connect`` flags (repeatable).

    ``role`` is ``"service"`` (listens on :data:`DEFAULT_ENDPOINT` unless told) or
    ``"client"`` (connects to it unless told); unset flags stay None for the caller's default.
    """
    listen = f" (default {DEFAULT_ENDPOINT})" if role == "service" else ""
    connect = f" (default {DEFAULT_ENDPOINT})" if role == "client" else ""
    p.add_argument(
        "--zenoh-listen",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to listen on{listen}; repeatable",
    )
    p.add_argument(
        "--zenoh-connect",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to{connect}; repeatable",
    )
    p.add_argument(
        "--zenoh-config",
        metavar="FILE",
        default=None,
        help="Zenoh JSON5 configuration (TLS, access control); its endpoints are used "
        "unless --zenoh-listen/--zenoh-connect are given",
    )


def default_endpoints(
    a: argparse.Namespace, *, role: str
) -> tuple[list[str], list[str], str | None]:
    """(listen, connect, config file) of parsed ``add_zenoh_arguments`` flags, with the
    role's default endpoint when neither a flag nor a config file gives one."""
    listen = list(a.zenoh_listen or [])
    connect = list(a.zenoh_connect or [])
    if a.zenoh_config is None and not listen and not connect:
        (listen if role == "service" else connect).append(DEFAULT_ENDPOINT)
    return listen, connect, a.zenoh_config
