"""``fdi security init DIR``: a throw-away certificate authority and the Zenoh configurations
of the secure profile (docs/operations.md, "Zenoh over TLS, with access control").

It writes, with ``openssl``:

- ``ca.pem``, ``ca.key`` -- the CA (keep ``ca.key`` off the hosts, or delete it once the
  certificates are made);
- per member (default ``fdi-service``, ``vessel-sim``, ``fdi-client``) and for the
  ``router``: ``NAME.key`` (mode 600) and ``NAME.pem``, CN = the name, subject alternative
  names the router's host, ``localhost`` and ``127.0.0.1``;
- ``router.json5`` -- ``fdi-router --zenoh-config router.json5``: mutual TLS, access control
  denying by default, every member allowed on the fleets' filter, ship and ``fdi/**`` keys;
  the fault-command key ``fleet/*/control/**`` only to its roles: ``--operators`` (default
  ``fdi-client``) send fault commands (query and put) and receive the acks; ``--publishers``
  (default ``vessel-sim``) answer them (declare the queryable, receive queries and puts,
  reply); any other member (the service) has no access to it;
- ``NAME.json5`` per member -- ``--zenoh-config NAME.json5`` for ``fdi-service``,
  ``fleet-sim`` and ``fdi``.

Certificates last ``--days`` (365). A peer without a certificate signed by this CA cannot
connect; one with an unlisted common name connects but is denied every key.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

__all__ = [
    "ACL_MESSAGES",
    "DEFAULT_MEMBERS",
    "DEFAULT_OPERATORS",
    "DEFAULT_PUBLISHERS",
    "add_parser",
    "cmd_security",
    "init",
]

#: the certificates made by default: the service, the simulator (or a user's publisher) and
#: a CLI client
DEFAULT_MEMBERS = ("fdi-service", "vessel-sim", "fdi-client")
#: the members that send fault commands, and those that answer them (the simulator)
DEFAULT_OPERATORS = ("fdi-client",)
DEFAULT_PUBLISHERS = ("vessel-sim",)
#: the keys every member may use, and the fault-command keys only the roles may
TRAFFIC_KEYS = ["fleet/*/filters/**", "fleet/*/ships/**", "fdi/**"]
CONTROL_KEYS = ["fleet/*/control/**"]
#: every message kind of Zenoh 1.x's access control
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


def _ssl(d: Path, *args: str) -> None:
    r = subprocess.run(["openssl", *args], capture_output=True, text=True, cwd=d, timeout=120)
    if r.returncode != 0:
        raise RuntimeError(f"openssl {args[0]} failed: {r.stderr.strip().splitlines()[-1:]}")


def _tls(d: Path, name: str, *, listen: bool) -> dict[str, Any]:
    side = "listen" if listen else "connect"
    return {
        "root_ca_certificate": str(d / "ca.pem"),
        f"{side}_private_key": str(d / f"{name}.key"),
        f"{side}_certificate": str(d / f"{name}.pem"),
        "enable_mtls": True,
    }


def _rule(rule_id: str, flows: list[str], messages: list[str], keys: list[str]) -> dict[str, Any]:
    """One allow rule of the access control."""
    return {
        "id": rule_id,
        "permission": "allow",
        "flows": flows,
        "messages": messages,
        "key_exprs": keys,
    }


def router_config(
    d: Path,
    host: str,
    port: int,
    members: list[str],
    operators: list[str] | None = None,
    publishers: list[str] | None = None,
) -> dict[str, Any]:
    """The router's configuration: mTLS, deny by default, every member on the fleets'
    traffic, the fault-command key to its roles only (module docstring)."""
    ops = [m for m in (operators or []) if m in members]
    pubs = [m for m in (publishers or []) if m in members]
    rules = [_rule("fleet-traffic", ["ingress", "egress"], ACL_MESSAGES, TRAFFIC_KEYS)]
    subjects = [{"id": "members", "cert_common_names": members}]
    policies = [{"rules": ["fleet-traffic"], "subjects": ["members"]}]
    roles = [
        # operators ask (query, put) and hear the acks (reply); no queryable of their own
        ("operators", ops, ("send-faults", ["query", "put"]),
         ("hear-acks", ["reply", "declare_queryable"])),
        # publishers answer: the queryable and subscriber, the queries and puts in, replies out
        ("publishers", pubs, ("answer-faults", ["declare_queryable", "declare_subscriber",
                                                "reply"]),
         ("take-faults", ["query", "put"])),
    ]  # fmt: skip
    for role, names, (in_id, in_msgs), (out_id, out_msgs) in roles:
        if not names:
            continue
        rules += [
            _rule(in_id, ["ingress"], in_msgs, CONTROL_KEYS),
            _rule(out_id, ["egress"], out_msgs, CONTROL_KEYS),
        ]
        subjects.append({"id": role, "cert_common_names": names})
        policies.append({"rules": [in_id, out_id], "subjects": [role]})
    return {
        "mode": "router",
        "listen": {"endpoints": [f"tls/{host}:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": _tls(d, "router", listen=True)}},
        "access_control": {
            "enabled": True,
            "default_permission": "deny",
            "rules": rules,
            "subjects": subjects,
            "policies": policies,
        },
    }


def client_config(d: Path, name: str, host: str, port: int) -> dict[str, Any]:
    """A member's configuration: a client of the router, with its own certificate."""
    return {
        "mode": "client",
        "connect": {"endpoints": [f"tls/{host}:{port}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tls": _tls(d, name, listen=False)}},
    }


def init(
    d: Path,
    *,
    members: tuple[str, ...] = DEFAULT_MEMBERS,
    operators: tuple[str, ...] = DEFAULT_OPERATORS,
    publishers: tuple[str, ...] = DEFAULT_PUBLISHERS,
    host: str = "localhost",
    port: int = 7448,
    days: int = 365,
) -> list[Path]:
    """Make the CA, the certificates and the configurations in ``d`` (module docstring);
    returns the files written. ValueError if ``d`` already holds a CA (nothing is
    overwritten) or openssl is missing."""
    if shutil.which("openssl") is None:
        raise ValueError("openssl is needed (Debian: apt-get install openssl)")
    if not members or any(not m.replace("-", "").replace("_", "").isalnum() for m in members):
        raise ValueError(f"--members {list(members)}: names of letters, digits, - and _")
    d.mkdir(parents=True, exist_ok=True)
    d = d.resolve()
    if (d / "ca.pem").exists():
        raise ValueError(f"{d} already holds a CA (ca.pem): choose an empty folder")
    _ssl(d, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out",
         "ca.pem", "-days", str(days), "-subj", "/CN=fleet-fdi CA")  # fmt: skip
    san = ",".join(dict.fromkeys([f"DNS:{host}", "DNS:localhost", "IP:127.0.0.1"]))
    (d / "leaf.ext").write_text(
        f"basicConstraints=CA:FALSE\nsubjectAltName={san}\nextendedKeyUsage=serverAuth,clientAuth\n"
    )
    written = [d / "ca.pem", d / "ca.key"]
    for n in ("router", *members):
        _ssl(d, "req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{n}.key", "-out",
             f"{n}.csr", "-subj", f"/CN={n}")  # fmt: skip
        _ssl(d, "x509", "-req", "-in", f"{n}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
             "-CAcreateserial", "-out", f"{n}.pem", "-days", str(days),
             "-extfile", "leaf.ext")  # fmt: skip
        (d / f"{n}.csr").unlink()
        written += [d / f"{n}.key", d / f"{n}.pem"]
    for key in [p for p in written if p.suffix == ".key"]:
        os.chmod(key, 0o600)
    conf = router_config(d, host, port, list(members), list(operators), list(publishers))
    (d / "router.json5").write_text(json.dumps(conf, indent=2) + "\n")
    written.append(d / "router.json5")
    for n in members:
        path = d / f"{n}.json5"
        path.write_text(json.dumps(client_config(d, n, host, port), indent=2) + "\n")
        written.append(path)
    return written


def add_parser(sub: Any) -> None:
    """The ``security`` subcommand (``init``) and its flags."""
    se = sub.add_parser("security", help="the secure profile's certificates and configurations")
    se_sub = se.add_subparsers(dest="security_command", required=True)
    si = se_sub.add_parser(
        "init",
        help="a throw-away CA, a certificate per member and the router's and members' Zenoh "
        "configurations (mutual TLS and access control)",
    )
    si.add_argument("dir", type=Path, help="an empty folder to write them to")
    si.add_argument(
        "--members",
        default=",".join(DEFAULT_MEMBERS),
        help="certificate common names allowed on the fleet keys (default %(default)s)",
    )
    si.add_argument(
        "--operators",
        default=",".join(DEFAULT_OPERATORS),
        help="members that may send fault commands (default %(default)s; '' none)",
    )
    si.add_argument(
        "--publishers",
        default=",".join(DEFAULT_PUBLISHERS),
        help="members that answer fault commands: simulators (default %(default)s)",
    )
    si.add_argument("--host", default="localhost", help="the router's host name")
    si.add_argument("--port", type=int, default=7448, help="the router's TLS port")
    si.add_argument("--days", type=int, default=365, help="how long the certificates last")


def cmd_security(a: argparse.Namespace) -> int:
    """``fdi security init DIR`` (clients/security.py)."""
    members = tuple(m for m in a.members.split(",") if m)
    operators = tuple(m for m in a.operators.split(",") if m)
    publishers = tuple(m for m in a.publishers.split(",") if m)
    try:
        files = init(
            a.dir,
            members=members,
            operators=operators,
            publishers=publishers,
            host=a.host,
            port=a.port,
            days=a.days,
        )
    except (ValueError, RuntimeError) as exc:
        print(f"fdi security init: {exc}", file=sys.stderr)
        return 2
    d = files[0].parent
    print(f"wrote {len(files)} files to {d}:")
    print(f"  router : fdi-router --zenoh-config {d / 'router.json5'}")
    for m in members:
        role = " [operator]" if m in operators else " [publisher]" if m in publishers else ""
        print(f"  {m:<7}: --zenoh-config {d / (m + '.json5')}  (key {d / (m + '.key')}){role}")
    print(f"keep {d / 'ca.key'} off the hosts (or delete it: it only signs new certificates)")
    return 0
