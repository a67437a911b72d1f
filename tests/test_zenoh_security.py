"""Zenoh over TLS with access control, on loopback: a Python router (``fdi-router``) with
mutual TLS and an ACL that lets only the simulator's and the service's certificates use the
``fleet/**`` and ``fdi/**`` keys; service and simulator run as processes with the client
configurations of docs/operations.md. Certificates are made here with openssl (a throw-away CA)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from fdi_service.zenoh_config import zenoh_config

from .conftest import free_port
from .procs import ENV, _sim, start_service

pytestmark = [pytest.mark.zenoh, pytest.mark.e2e]
MEMBERS = ("fdi-service", "vessel-sim")
#: every message kind of Zenoh 1.x's access control, allowed to members on the fleet keys
ACL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]


def make_certificates(d: Path, names: tuple[str, ...]) -> None:
    """A CA and, per name, a key and a certificate (CN = name, SAN localhost, 127.0.0.1)."""

    def ssl(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=d, timeout=60)

    ssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out",
        "ca.pem", "-days", "2", "-subj", "/CN=fleet-fdi test CA")  # fmt: skip
    (d / "leaf.ext").write_text(
        "basicConstraints=CA:FALSE\nsubjectAltName=DNS:localhost,IP:127.0.0.1\n"
        "extendedKeyUsage=serverAuth,clientAuth\n"
    )
    for n in names:
        ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{n}.key", "-out", f"{n}.csr",
            "-subj", f"/CN={n}")  # fmt: skip
        ssl("x509", "-req", "-in", f"{n}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-CAcreateserial", "-out", f"{n}.pem", "-days", "2",
            "-extfile", "leaf.ext")  # fmt: skip


def tls(d: Path, name: str, *, listen: bool) -> dict[str, Any]:
    side = "listen" if listen else "connect"
    return {
        "root_ca_certificate": str(d / "ca.pem"),
        f"{side}_private_key": str(d / f"{name}.key"),
        f"{side}_certificate": str(d / f"{name}.pem"),
        "enable_mtls": True,
    }


def router_config(d: Path, port: int) -> dict[str, Any]:
    """The router configuration of docs/operations.md: mTLS, deny by default, members on the
    fleet keys."""
    return {
        "mode": "router",
        "listen": {"endpoints": [f"tls/localhost:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls(d, "router", listen=True)}},
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": [
                {
                    "id": "fleet-traffic",
                    "permission": "allow",
                    "flows": ["ingress", "egress"],
                    "messages": ACL_MESSAGES,
                    "key_exprs": ["fleet/**", "fdi/**"],
                }
            ],
            "subjects": [{"id": "members", "cert_common_names": list(MEMBERS)}],
            "policies": [{"rules": ["fleet-traffic"], "subjects": ["members"]}],
        },
    }


def client_config(d: Path, name: str, port: int) -> Path:
    """The client configuration of docs/operations.md for one certificate; written as a file."""
    conf = {
        "mode": "client",
        "connect": {"endpoints": [f"tls/localhost:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": tls(d, name, listen=False)}},
    }
    path = d / f"{name}.json5"
    path.write_text(json.dumps(conf, indent=2))
    return path


def test_tls_router_with_access_control(tmp_path: Path) -> None:
    import zenoh

    certs = tmp_path / "certs"
    certs.mkdir()
    make_certificates(certs, ("router", *MEMBERS, "intruder"))
    port = free_port()
    (tmp_path / "router.json5").write_text(json.dumps(router_config(certs, port), indent=2))
    router = subprocess.Popen(
        [sys.executable, "-m", "fdi_service.router",
         "--zenoh-config", str(tmp_path / "router.json5")],
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )  # fmt: skip
    svc = None
    try:
        assert router.stdout is not None
        first = router.stdout.readline()
        assert "router ready" in first or "fdi-router" in first, first
        svc = start_service(
            tmp_path, "--zenoh-config", str(client_config(certs, "fdi-service", port))
        )
        sim = _sim(svc, steps=2300)
        sim = [a for a in sim if a not in ("--zenoh-connect", svc.endpoint)]
        sim += ["--zenoh-config", str(client_config(certs, "vessel-sim", port))]
        subprocess.run(sim, check=True, timeout=120, capture_output=True, env=ENV)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            fleets = svc.get("/fleets").json()
            if fleets and fleets[0]["windows"] >= 1:
                break
            time.sleep(0.3)
        assert fleets and fleets[0]["state"] == "monitoring" and fleets[0]["windows"] >= 1
        key = "fleet/default/filters/0/estimates"

        def dropped() -> int:
            return int(svc.get("/health").json()["ingest"]["dropped_total"])

        def wait_dropped(n: int, timeout: float = 60.0) -> int:
            """Poll until the service has counted ``n`` drops (bounded; no fixed sleep)."""
            end = time.monotonic() + timeout
            while dropped() < n and time.monotonic() < end:
                time.sleep(0.2)
            return dropped()

        member_conf = zenoh_config(mode=None, file=client_config(certs, "vessel-sim", port))
        with zenoh.open(member_conf) as member:
            health = [r for r in member.get("fdi/default/health/**", timeout=5.0) if r.ok]
            assert len(health) == 4  # the service answers members
            member.put(key, b"GARBAGEGARBAGE")
            # a member's message reaches the service (and is checked)
            assert wait_dropped(1) == 1

            intruder_conf = zenoh_config(mode=None, file=client_config(certs, "intruder", port))
            with zenoh.open(intruder_conf) as intruder:
                got = [r for r in intruder.get("fdi/default/health/**", timeout=3.0) if r.ok]
                assert got == []
                intruder.put(key, b"GARBAGEGARBAGE")
                intruder.put("fleet/default/control/faults", b"{}")
                # a member's message sent after the intruder's: once it is counted, an
                # intruder's message that had got through would have been counted too
                member.put(key, b"GARBAGEGARBAGE")
                assert wait_dropped(2) == 2
        assert dropped() == 2  # the router dropped the intruder's messages

        # no client certificate: mutual TLS refuses the connection
        no_cert = {"root_ca_certificate": str(certs / "ca.pem")}
        bare = {
            "mode": "client",
            "connect": {"endpoints": [f"tls/localhost:{port}"]},
            "transport": {"link": {"tls": no_cert}},
        }
        (tmp_path / "bare.json5").write_text(json.dumps(bare))
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh_config(mode=None, file=tmp_path / "bare.json5")).close()
        # and a plain TCP client cannot reach the TLS port at all
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh_config(mode="client", connect=[f"tcp/127.0.0.1:{port}"])).close()
    finally:
        if svc is not None:
            svc.stop()
        router.terminate()
        router.wait(timeout=15)
        if router.stdout is not None:
            router.stdout.close()
