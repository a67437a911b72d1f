"""Building Zenoh configurations at the command-line edge (peer on loopback by default)."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from typing import Any

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def zenoh_config(
    *, listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer"
) -> Any:
    """A ``zenoh.Config`` with multicast scouting off and the given endpoints.

    Parameters
    ----------
    listen, connect : sequences of str
        Zenoh endpoints such as ``tcp/127.0.0.1:7447``.
    mode : {"peer", "client", "router"}
    """
    import zenoh

    conf = zenoh.Config()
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
