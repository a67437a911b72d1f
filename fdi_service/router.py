"""``fdi-router``: a Zenoh router in a Python process (no ``zenohd`` binary is needed).

Routers carry the traffic between hosts and are where TLS and access control are enforced
(docs/operations.md "Zenoh over TLS, with access control"):

    fdi-router --zenoh-config router.json5
    fdi-router --zenoh-listen tcp/0.0.0.0:7447

It runs until SIGTERM or SIGINT and closes its session on the way out.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from collections.abc import Sequence

from .zenoh_config import add_zenoh_arguments, default_endpoints, zenoh_config

log = logging.getLogger("fdi_service.router")


def main(argv: Sequence[str] | None = None) -> None:
    import zenoh

    p = argparse.ArgumentParser(prog="fdi-router", description=__doc__)
    add_zenoh_arguments(p, role="service")
    p.add_argument("--log-level", default="INFO")
    a = p.parse_args(argv)
    logging.basicConfig(level=a.log_level.upper(), format="%(asctime)s %(levelname)s %(message)s")
    listen, connect, file = default_endpoints(a, role="service")
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    with zenoh.open(zenoh_config(listen=listen, connect=connect, file=file, mode="router")) as s:
        log.info("fdi-router %s up (listen %s, config %s)", s.zid(), listen or "from file", file)
        print("router ready", flush=True)
        stop.wait()
    log.info("fdi-router stopped")


if __name__ == "__main__":
    main()
