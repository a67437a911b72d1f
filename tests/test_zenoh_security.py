"""Zenoh over TLS with access control, on loopback: a Python router (``fdi-router``) with
mutual TLS and an ACL that lets only the members' certificates use the ``fleet/**`` and
``fdi/**`` keys, and only the operator's send fault commands; service, simulator and CLI
run as processes with the client configurations ``fdi security init`` writes (a throw-away
CA, with openssl)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from clients.security import client_config
from fdi_service.zenoh_config import zenoh_config

from .conftest import free_port
from .procs import ENV, _sim, start_service

pytestmark = [pytest.mark.zenoh, pytest.mark.e2e]
MEMBERS = ("fdi-service", "vessel-sim", "fdi-client")


def signed_by_the_ca(d: Path, name: str, port: int) -> None:
    """One more certificate from the CA ``fdi security init`` made (CN = name): a peer the
    CA vouches for but the access control does not list."""

    def ssl(*args: str) -> None:
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=d, timeout=60)

    ssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out",
        f"{name}.csr", "-subj", f"/CN={name}")  # fmt: skip
    ssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
        "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", "leaf.ext")  # fmt: skip
    (d / f"{name}.json5").write_text(json.dumps(client_config(d, name, "localhost", port)))


@pytest.mark.slow
def test_tls_router_with_access_control(tmp_path: Path) -> None:
    import zenoh

    certs = tmp_path / "certs"
    port = free_port()
    init = subprocess.run(
        [sys.executable, "-m", "clients.cli", "security", "init", str(certs),
         "--members", ",".join(MEMBERS), "--port", str(port), "--days", "2"],
        capture_output=True, text=True, timeout=120, env=ENV,
    )  # fmt: skip
    assert init.returncode == 0, init.stderr
    assert "fdi-router --zenoh-config" in init.stdout
    assert oct((certs / "fdi-service.key").stat().st_mode)[-3:] == "600"
    signed_by_the_ca(certs, "intruder", port)
    router = subprocess.Popen(
        [sys.executable, "-m", "fdi_service.router",
         "--zenoh-config", str(certs / "router.json5")],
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
        svc = start_service(tmp_path, "--zenoh-config", str(certs / "fdi-service.json5"))
        sim_args = _sim(svc, steps=2300)
        sim_args = [a for a in sim_args if a not in ("--zenoh-connect", svc.endpoint)]
        sim_args += ["--zenoh-config", str(certs / "vessel-sim.json5")]
        subprocess.run(sim_args, check=True, timeout=120, capture_output=True, env=ENV)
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

        member_conf = zenoh_config(mode=None, file=certs / "vessel-sim.json5")
        with zenoh.open(member_conf) as member:
            health = [r for r in member.get("fdi/default/health/**", timeout=5.0) if r.ok]
            assert len(health) == 4  # the service answers members
            member.put(key, b"GARBAGEGARBAGE")
            # a member's message reaches the service (and is checked)
            assert wait_dropped(1) == 1

            intruder_conf = zenoh_config(mode=None, file=certs / "intruder.json5")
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

        # fault commands: the operator's are answered, the service's never reach the simulator
        sim = subprocess.Popen(
            [*sim_args, "--fault-injection", "any", "--steps", "100000", "--speed", "20"],
            env=ENV,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:

            def inject(member: str) -> subprocess.CompletedProcess[str]:
                return subprocess.run(
                    [sys.executable, "-m", "clients.cli", "inject", "--zenoh-config",
                     str(certs / f"{member}.json5"), "--filter", "2", "--param", "d11",
                     "--change", "1%", "--at", "1e6", "--timeout", "5"],
                    capture_output=True, text=True, timeout=60, env=ENV,
                )  # fmt: skip

            deadline = time.monotonic() + 60
            op = inject("fdi-client")
            while op.returncode != 0 and time.monotonic() < deadline:  # the simulator starts
                op = inject("fdi-client")
            assert op.returncode == 0 and "accepted" in op.stdout, op.stdout + op.stderr
            for member in ("fdi-service", "vessel-sim"):  # members without the operator role
                r = inject(member)
                assert r.returncode == 1 and "accepted" not in r.stdout, (member, r.stdout)
        finally:
            sim.kill()
            sim.wait()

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
